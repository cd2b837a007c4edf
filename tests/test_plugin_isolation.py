"""Plugins that misbehave at import, or whose checks would pass wrongly (issue 47, family 2), written by the test as
real modules: each is refused in one line before anything is recorded, and auxrl itself goes on (a plugin that
exits or hangs is imported first in a process of its own, with a time limit)."""

from __future__ import annotations

import textwrap
import time

import pytest

from commands import main as cli
from tests.test_grid import spec_text, write_spec
from tests.test_plugins import GOOD_TASK, fresh_registry  # noqa: F401 (a fixture)


def _refused(tmp_path, capsys, module: str, aux: str = "fsp") -> str:
    """``auxrl submit`` of a one-trial grid with ``--plugin module``: exit 2, its one line (nothing recorded)."""
    path = write_spec(tmp_path, spec_text("iso", algos="[td3]", aux=f"[{aux}]", seeds="[0]"))
    code = cli.main(["submit", str(path), "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db", "--plugin", module])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "Traceback" not in err, err
    assert err.startswith("auxrl submit: error: ") and not (tmp_path / "mlflow.db").exists(), err
    return err


@pytest.mark.parametrize(("source", "message"), [
    ("import sys\nsys.exit(0)", "plugin myplug_exit: its import called sys.exit(0)"),
    ("import os\nos._exit(0)", "plugin myplug_exit: its import ended the Python process (exit code 0"),
    ("import os\nos._exit(3)", "plugin myplug_exit: its import ended the Python process (exit code 3"),
    ("X = 1", "plugin myplug_exit: imported, but it registered no auxiliary task and no agent (a module of the "
              "standard library"),
])
def test_a_plugin_that_exits_or_registers_nothing_at_import_is_refused_and_auxrl_goes_on(
        tmp_path, monkeypatch, capsys, fresh_registry, source, message):  # noqa: F811
    monkeypatch.chdir(tmp_path)
    (tmp_path / "myplug_exit.py").write_text(source + "\n")
    assert message in _refused(tmp_path, capsys, "myplug_exit")


def test_a_module_of_the_standard_library_is_not_a_plugin(tmp_path, monkeypatch, capsys, fresh_registry):  # noqa: F811
    monkeypatch.chdir(tmp_path)
    assert "plugin json: imported, but it registered no auxiliary task and no agent" in _refused(
        tmp_path, capsys, "json")


def test_an_import_that_never_returns_is_stopped_at_the_time_limit(tmp_path, monkeypatch, capsys,
                                                                   fresh_registry):  # noqa: F811
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("AUXRL_PLUGIN_TIMEOUT", "8")
    (tmp_path / "myplug_hang.py").write_text("import time\nwhile True:\n    time.sleep(1)\n")
    started = time.monotonic()
    err = _refused(tmp_path, capsys, "myplug_hang")
    assert "plugin myplug_hang: its import did not return within 8 s" in err and "AUXRL_PLUGIN_TIMEOUT" in err
    assert time.monotonic() - started < 60


def test_a_package_whose_submodule_registers_is_told_to_name_the_submodule(tmp_path, monkeypatch, capsys,
                                                                           fresh_registry):  # noqa: F811
    monkeypatch.chdir(tmp_path)
    (tmp_path / "myplug_pkg").mkdir()
    (tmp_path / "myplug_pkg" / "__init__.py").write_text("")
    (tmp_path / "myplug_pkg" / "tasks.py").write_text(textwrap.dedent(
        GOOD_TASK.format(name="pkgtask", width="1", target="b.rew[:, None]")))
    err = _refused(tmp_path, capsys, "myplug_pkg")
    assert "registered no auxiliary task and no agent; myplug_pkg.tasks registers: name it instead" in err, err
    path = write_spec(tmp_path, spec_text("iso2", algos="[td3]", aux="[pkgtask]", seeds="[0]"))
    assert cli.main(["submit", str(path), "--dry-run", "--plugin", "myplug_pkg.tasks"]) == 0  # the submodule is one


@pytest.mark.parametrize(("target", "message"), [
    ("torch.zeros(8, 1)", "its target has shape (8, 1) for a batch of 64, not (64, 1)"),  # the spec batch
    ("b.rew[:, None].double()", "its target is float64, not the batch's float32"),
    ("(b.rew[:, None] > 0)", "its target is bool, not the batch's float32"),
])
def test_a_target_is_probed_at_the_trials_batch_size_and_dtype(tmp_path, monkeypatch, capsys, fresh_registry,  # noqa: F811
                                                               target, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "myplug_tgt.py").write_text("import torch\n" + textwrap.dedent(
        GOOD_TASK.format(name="tgttask", width="1", target=target)))
    err = _refused(tmp_path, capsys, "myplug_tgt", aux="tgttask")
    assert "auxiliary task tgttask (plugin myplug_tgt): " + message in err, err


def test_an_agent_config_that_loosens_the_rules_is_refused_at_registration(tmp_path, monkeypatch, capsys,
                                                                          fresh_registry):  # noqa: F811
    monkeypatch.chdir(tmp_path)
    (tmp_path / "myplug_loose.py").write_text(textwrap.dedent("""
        from pydantic import ConfigDict
        from workers.agents import register_agent
        from workers.td3 import TD3Config
        from workers.td3_torch import TD3

        class LooseConfig(TD3Config):
            model_config = ConfigDict(extra="allow", allow_inf_nan=True)

        register_agent("loosetd3", TD3, LooseConfig)
    """))
    err = _refused(tmp_path, capsys, "myplug_loose")
    assert "cannot register agent 'loosetd3': its config loosens auxrl's rules" in err, err
    assert "LooseConfig.extra='allow'" in err and "LooseConfig.allow_inf_nan=True" in err


def test_a_plugin_another_plugin_imports_is_still_a_plugin_when_named(tmp_path, monkeypatch, capsys,
                                                                      fresh_registry):  # noqa: F811
    """Plugin A imports plugin B, whose names then carry A's origin; naming B after A still finds what B defines
    (where it was registered from), instead of refusing B as registering nothing."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "myplug_b.py").write_text(textwrap.dedent(GOOD_TASK.format(name="btask", width="1",
                                                                           target="b.rew[:, None]")))
    (tmp_path / "myplug_a.py").write_text("import myplug_b  # noqa: F401\n")
    path = write_spec(tmp_path, spec_text("ab", algos="[td3]", aux="[btask]", seeds="[0]"))
    assert cli.main(["submit", str(path), "--dry-run", "--plugin", "myplug_a", "--plugin", "myplug_b"]) == 0, \
        capsys.readouterr().err
