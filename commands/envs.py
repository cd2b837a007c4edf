"""``auxrl envs``: the paper's environments, their aliases and every usable gymnasium id."""

from __future__ import annotations

import argparse


def cmd_envs(args: argparse.Namespace) -> int:
    import textwrap

    from workers.envs import ENV_DEFAULTS, PAPER_ALIASES, catalogue

    aliases = {new: old for old, new in PAPER_ALIASES.items()}
    print("The paper's environments (Table 1 defaults; the paper's ids work as aliases):\n")
    print(f"  {'env':<20} {'paper id':<20} {'OFENet':<8} {'warm-up':>7}  {'predicted':<10} score")
    for env_id, p in ENV_DEFAULTS.items():
        print(f"  {env_id:<20} {aliases.get(env_id, env_id):<20} {f'{p.layers} x {p.units}':<8} "
              f"{p.warmup_steps:>7}  {p.target_dim or 'all'!s:<10} {p.score}")
    entries = catalogue()
    usable = [e for e in entries if e.usable and e.env_id not in ENV_DEFAULTS]
    print(f"\nOther ids TD3/SAC can run ({len(usable)}, continuous actions; OFENet 8 x 30, warm-up 10,000):")
    for family in sorted({e.family for e in usable}):
        ids = " ".join(e.env_id for e in usable if e.family == family)
        print(f"\n  {family}:")
        print(textwrap.fill(ids, width=100, initial_indent="    ", subsequent_indent="    "))
    discrete = [e.env_id for e in entries if e.why_not == "discrete actions"]
    unbuildable = [e.env_id for e in entries if e.why_not.startswith("cannot")]
    refused = (f"Refused: {len(discrete)} ids with discrete actions (TD3 and SAC act in a continuous Box), e.g. "
               f"{', '.join(discrete[:4])}; {len(unbuildable)} that cannot be built here (mujoco-py -v2/-v3 ids, "
               f"Box2D without its package), e.g. {', '.join(unbuildable[:4])}.")
    print("\n" + textwrap.fill(refused, width=100))
    return 0
