import pytest

from workers.metrics import Curve, Reference, baseline_reference, normalized_max_return, se80


def test_reference_from_baseline_seeds_by_hand():
    # seed-mean curve: [-1200, -700, -200, -150]; R0 = mean(-1300, -1100) = -1200; Rmax = -150
    a = Curve.of([0, 10, 20, 30], [-1300, -800, -250, -100])
    b = Curve.of([0, 10, 20, 30], [-1100, -600, -150, -200])
    ref = baseline_reference([a, b])
    assert ref.r0 == -1200 and ref.rmax == -150
    assert ref.threshold == pytest.approx(-1200 + 0.8 * 1050)  # -360


def test_se80_and_normalised_max_with_negative_returns_by_hand():
    ref = Reference(r0=-1200.0, rmax=-150.0)  # threshold -360
    run = Curve.of([0, 10, 20, 30, 40], [-1250, -900, -370, -360, -100])
    assert se80(run, ref, total_steps=40) == pytest.approx(30 / 40)
    assert normalized_max_return(run, ref) == pytest.approx((-100 + 1200) / 1050)


def test_se80_of_a_run_that_never_reaches_the_threshold_is_none():
    ref = Reference(r0=0.0, rmax=100.0)
    run = Curve.of([0, 50, 100], [0.0, 79.9, 50.0])
    assert se80(run, ref, total_steps=100) is None
    assert normalized_max_return(run, ref) == pytest.approx(0.799)


def test_baseline_scores_one_and_reaches_threshold_before_its_peak():
    curve = Curve.of([0, 1000, 2000, 3000], [10.0, 50.0, 90.0, 110.0])
    ref = baseline_reference([curve])
    assert normalized_max_return(curve, ref) == pytest.approx(1.0)
    assert se80(curve, ref, total_steps=3000) == pytest.approx(2000 / 3000)  # threshold 90


def test_success_rate_curves_work_the_same():
    ref = baseline_reference([Curve.of([0, 5, 10], [0.0, 0.2, 0.5])])
    assert ref.threshold == pytest.approx(0.4)
    assert se80(Curve.of([0, 5, 10], [0.0, 0.45, 0.9]), ref, total_steps=10) == pytest.approx(0.5)
    assert normalized_max_return(Curve.of([0, 5, 10], [0.0, 0.45, 0.9]), ref) == pytest.approx(1.8)


def test_baseline_that_never_improves_is_degenerate_not_a_division_by_zero():
    ref = baseline_reference([Curve.of([0, 10], [0.0, 0.0]), Curve.of([0, 10], [0.0, 0.0])])
    assert ref.degenerate
    assert se80(Curve.of([0, 10], [0.0, 1.0]), ref, 10) is None
    assert normalized_max_return(Curve.of([0, 10], [0.0, 1.0]), ref) is None


def test_a_baseline_range_below_5_percent_of_r0_is_degenerate_never_a_huge_ratio():
    # FetchSlideDense without HER: the dense return moves from -10.0 to -9.8 at best (2% of |R0|).
    ref = baseline_reference([Curve.of([0, 10], [-10.0, -9.8])])
    assert ref.degenerate and normalized_max_return(Curve.of([0, 10], [-10.0, -8.0]), ref) is None
    assert not baseline_reference([Curve.of([0, 10], [-10.0, -9.0])]).degenerate  # 10%: a real range
    assert not baseline_reference([Curve.of([0, 10], [0.0, 0.02])]).degenerate  # a return from 0: any gain counts


def test_a_success_baseline_within_its_evaluation_noise_is_degenerate():
    """FetchSlide without HER: the baseline's success wanders a few points around its start (0.03 at step 0
    here); a ratio by that range would turn a task's 0.2 into a normalised 8. Ten points of success or less
    normalise nothing; more do."""
    noise = baseline_reference([Curve.of([0, 10, 20], [0.03, 0.07, 0.05])], success=True)
    assert noise.degenerate and se80(Curve.of([0, 10], [0.0, 0.2]), noise, 20) is None
    assert normalized_max_return(Curve.of([0, 10], [0.0, 0.2]), noise) is None
    assert baseline_reference([Curve.of([0, 10], [0.03, 0.13])], success=True).degenerate  # not above 0.1
    learned = baseline_reference([Curve.of([0, 10], [0.03, 0.35])], success=True)
    assert not learned.degenerate and normalized_max_return(Curve.of([0, 10], [0.0, 0.67]), learned) == \
        pytest.approx(2.0)
    assert not baseline_reference([Curve.of([0, 10], [0.03, 0.07])]).degenerate  # the same numbers as a return


def test_baseline_seed_mean_uses_shared_evaluation_steps():
    # A seed that stopped early only contributes where both were evaluated.
    ref = baseline_reference([Curve.of([0, 10, 20], [0, 10, 100]), Curve.of([0, 10], [2, 30])])
    assert ref.r0 == 1 and ref.rmax == 20


def test_bad_curves_and_missing_baselines_are_errors():
    with pytest.raises(ValueError, match="step 0"):
        baseline_reference([Curve.of([5, 10], [0, 1])])
    with pytest.raises(ValueError, match="no baseline"):
        baseline_reference([])
    with pytest.raises(ValueError, match="increasing"):
        Curve.of([0, 10, 10], [0, 1, 2])
