"""``auxrl tune``'s bad input and resume (issue 47, family 5), on real Optuna storages written by the test: each
refusal is one line naming the field or the study and what to do, before Ray starts or anything is recorded."""

from __future__ import annotations

import optuna
import pytest
from optuna.storages.journal import JournalFileBackend

from commands import main as cli
from tests.test_tuning import GOOD_SPACE, SPEC


def _tune(tmp_path, capsys, *extra: str, space: str = GOOD_SPACE, storage_line: str = "") -> tuple[int, str]:
    spec = tmp_path / "spec.yaml"
    text = SPEC.format(space=space, storage=tmp_path / "ray")
    spec.write_text(text.replace("  asha:", f"{storage_line}  asha:") if storage_line else text)
    code = cli.main(["tune", str(spec), "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db", *extra])
    err = capsys.readouterr().err.strip()
    return code, err


def _study_with_a_trial(tmp_path, space: str | None = None) -> None:
    journal = tmp_path / "ray" / "optuna" / "tt.journal"
    journal.parent.mkdir(parents=True, exist_ok=True)
    study = optuna.create_study(study_name="tt.Pendulum-v1.td3.fsp", direction="maximize",
                                storage=optuna.storages.JournalStorage(JournalFileBackend(str(journal))))
    study.add_trial(optuna.trial.create_trial(params={"units": 4}, distributions={
        "units": optuna.distributions.CategoricalDistribution([4, 8])}, value=0.5))
    if space is not None:
        study.set_user_attr("auxrl.space", space)


@pytest.mark.parametrize(("space", "n_trials", "message"), [
    ("{units: [4, 100000]}", 3, "units: 100000 is outside what ofenet.units takes"),
    ("{lr: {low: 1.0e-4, high: 3}}", 3, "lr: 3 is outside what ofenet.lr takes"),
    (GOOD_SPACE, 10**7, "tune.n_trials"),
])
def test_a_space_outside_the_models_bounds_or_an_endless_search_is_refused_before_ray(
        tmp_path, capsys, space, n_trials, message):
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.format(space=space, storage=tmp_path / "ray").replace("n_trials: 3", f"n_trials: {n_trials}"))
    assert cli.main(["tune", str(spec), "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "Traceback" not in err, err  # a spec's errors: a line per field, each named
    assert err.startswith("auxrl tune: error: ") and len(err.splitlines()) == 2
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "ray").exists()


def test_a_rerun_without_resume_does_not_add_to_a_study_in_silence(tmp_path, capsys):
    _study_with_a_trial(tmp_path)
    code, err = _tune(tmp_path, capsys)
    assert code == 2 and "study tt.Pendulum-v1.td3.fsp already holds 1 finished trials" in err, err
    assert "--resume" in err and "\n" not in err


def test_resume_with_another_space_is_one_line(tmp_path, capsys):
    _study_with_a_trial(tmp_path, space='{"units": [4, 8]}')
    code, err = _tune(tmp_path, capsys, "--resume")
    assert code == 2 and "--resume: study tt.Pendulum-v1.td3.fsp searched tune.space" in err, err
    assert "resume it with the space it was started with" in err and "\n" not in err


def test_a_storage_that_is_not_optunas_is_one_line(tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("these are my notes, not a journal\n{broken\n")
    code, err = _tune(tmp_path, capsys, storage_line=f"  storage: {notes}\n")
    assert code == 2 and f"tune.storage {notes}" in err and "Traceback" not in err and "\n" not in err, err
    assert notes.read_text() == "these are my notes, not a journal\n{broken\n"  # and it was not written to
