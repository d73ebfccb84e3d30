"""The command line's small frictions: recordings never silently replaced,
``--duration-s`` an upper bound, messages in the CLI's words, ``--help`` complete,
no PyBullet banner, quiet progress bars off a terminal, ``reflexd plot``."""

from __future__ import annotations

from pathlib import Path

import pytest

from reflexd.daemon.cli.commands import main

# ---------------------------------------------------------------- 1. recordings never overwritten

def test_synth_refuses_to_replace_a_recorded_trial(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demos"
    assert main(["record", "--arm", "sim", "--label", "ordinary", "--trials", "1", "--out", str(out)]) == 0
    recorded = out / "ordinary-000.mcap"
    before = recorded.read_bytes()
    capsys.readouterr()
    assert main(["synth", "--out", str(out), "--trials", "1"]) == 2
    err = capsys.readouterr().err
    assert str(recorded) in err and "--overwrite" in err
    assert recorded.read_bytes() == before
    assert sorted(p.name for p in out.glob("*.mcap")) == ["ordinary-000.mcap"]  # nothing half-written
    assert main(["synth", "--out", str(out), "--trials", "1", "--overwrite"]) == 0
    assert recorded.read_bytes() != before and len(list(out.glob("*.mcap"))) == 13


def test_record_after_synth_numbers_its_trials_after_the_folders(tmp_path: Path) -> None:
    out = tmp_path / "demos"
    assert main(["synth", "--out", str(out), "--trials", "1"]) == 0
    before = (out / "ordinary-000.mcap").read_bytes()
    assert main(["record", "--arm", "sim", "--label", "ordinary", "--trials", "1", "--out", str(out)]) == 0
    assert (out / "ordinary-000.mcap").read_bytes() == before
    assert (out / "ordinary-001.mcap").exists()


def test_the_writer_refuses_an_existing_file_when_asked(tmp_path: Path) -> None:
    from reflexd.daemon.recording.trials import read_trial, write_trial
    from reflexd.sim_backend.demonstrator.trials import synthesize

    t = synthesize(trials_per_condition=1, seed=1)[0]
    p = tmp_path / "t.mcap"
    p.write_bytes(b"keep")
    with pytest.raises(FileExistsError, match="t.mcap"):
        write_trial(p, t, overwrite=False)
    assert p.read_bytes() == b"keep"
    write_trial(p, t)  # the library's default replaces
    assert read_trial(p).trial_id == t.trial_id


def test_record_calibrate_refuses_an_existing_file_before_recording(tmp_path: Path, capsys) -> None:
    p = tmp_path / "calib.mcap"
    p.write_bytes(b"keep")
    assert main(["record", "--calibrate", "--arm", "sim", "-o", str(p)]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "--overwrite" in err and p.read_bytes() == b"keep"


# ---------------------------------------------------------------- 2. --duration-s an upper bound

@pytest.fixture(scope="module")
def skill_path(tmp_path_factory, learned_skill) -> Path:
    from reflexd.skills.skillfile import save_skill

    p = tmp_path_factory.mktemp("fric") / "skill.json"
    save_skill(learned_skill, p)
    return p


def _run(skill_path: Path, capsys, *extra: str) -> tuple[str, int]:
    import re

    capsys.readouterr()
    assert main(["run", "--skill", str(skill_path), "--start", "4,6,0.5", "--goal", "18,4,0.5",
                 "--unit", "cm", "--no-socket", "--emg", "none", *extra]) == 0
    m = re.search(r"run ended in IDLE: (.+?) \((\d+) ticks", capsys.readouterr().out)
    assert m, "no run summary"
    return m.group(1), int(m.group(2))


def test_a_long_duration_does_not_extend_the_run(skill_path: Path, capsys) -> None:
    reason, plain = _run(skill_path, capsys)
    assert reason == "task done" and plain < 10_000
    reason, bounded = _run(skill_path, capsys, "--duration-s", "60")
    assert (reason, bounded) == ("task done", plain)  # not 60 000 ticks of holding the goal
    reason, held = _run(skill_path, capsys, "--duration-s", "60", "--hold-s", "0.25")
    assert (reason, held) == ("task done", plain + 250)  # the hold is asked for
    reason, short = _run(skill_path, capsys, "--duration-s", "0.5", "--hold-s", "5")
    assert (reason, short) == ("duration reached", 500 + 200)  # the bound wins; then the 200 ms ramp


def test_hold_s_is_a_checked_key(tmp_path: Path) -> None:
    from reflexd.daemon.config.root import Config
    from reflexd.daemon.config.values import ConfigError

    assert Config().run.hold_s == 0.0
    with pytest.raises(ConfigError, match="run.hold_s"):
        Config().with_overrides(**{"run.hold_s": -1.0})


# ---------------------------------------------------------------- 3. messages in the CLI's words

TALL = ["--start", "4,6,0.5", "--goal", "18,4,0.5", "--obstacle", "10,5,12", "--strategy", "left",
        "--unit", "cm"]


def test_the_python_api_keeps_its_wording_with_the_remedy_as_data(learned_skill) -> None:
    import numpy as np

    from reflexd.skills.generalize import GeneralizationError, ReactionTooLate, generalize

    with pytest.raises(GeneralizationError) as info:
        generalize(learned_skill, np.array([0.04, 0.06, 0.005]), np.array([0.18, 0.04, 0.005]),
                   np.array([0.10, 0.05, 0.12]), 1.0)
    e = info.value
    assert str(e).endswith("; pass extrapolate=True to generalise anyway")
    assert e.override == "extrapolate" and e.reason.startswith("height 0.12") and "pass" not in e.reason
    assert e.describe("--extrapolate").endswith("; pass --extrapolate to generalise anyway")
    late = ReactionTooLate("too close", advice="move the obstacle", override="extrapolate")
    assert str(late) == "too close; move the obstacle or pass extrapolate=True"
    assert late.describe() == "too close; move the obstacle"


def test_generalize_names_the_flag(skill_path: Path, tmp_path: Path, capsys) -> None:
    assert main(["generalize", str(skill_path), *TALL, "--out", str(tmp_path / "r.csv")]) == 2
    err = capsys.readouterr().err
    assert "pass --extrapolate to generalise anyway" in err and "extrapolate=True" not in err
    out = str(tmp_path / "r.csv")
    assert main(["generalize", str(skill_path), *TALL, "--out", out, "--extrapolate"]) == 0


def test_run_says_it_never_extrapolates(skill_path: Path, capsys) -> None:
    assert main(["run", "--skill", str(skill_path), *TALL, "--no-socket", "--emg", "none"]) == 2
    err = capsys.readouterr().err
    assert "height 0.12" in err and "a run never extrapolates" in err and "extrapolate=True" not in err


# ---------------------------------------------------------------- 4. --help complete

def _subcommands():
    import argparse

    from reflexd.daemon.cli.commands import build_parser

    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices


def test_every_option_of_every_command_has_help_and_shows_its_default() -> None:
    import argparse

    missing, no_default = [], []
    for name, sp in _subcommands().items():
        text = " ".join(sp.format_help().split())
        fmt = sp._get_formatter()
        for a in sp._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            flag = a.option_strings[0] if a.option_strings else a.dest
            if not (a.help or "").strip():
                missing.append(f"{name} {flag}")
                continue
            shown = fmt._expand_help(a)  # the option's help as printed
            d = a.default
            if a.option_strings and d not in (None, False, argparse.SUPPRESS):
                value = f"{d:g}" if isinstance(d, float) else str(d)
                if "default" not in shown or value not in shown:
                    no_default.append(f"{name} {flag}: {shown}")
            if a.choices is not None and a.option_strings:
                assert "{" + ",".join(map(str, a.choices)) + "}" in text, (name, flag)
    assert not missing, f"options without help: {missing}"
    assert not no_default, f"options whose default is not shown: {no_default}"


@pytest.mark.parametrize("command", ["run", "record", "devices"])
def test_the_backend_flags_name_every_backend(command: str) -> None:
    from reflexd.daemon.loop.backends import ARM_BACKENDS, EMG_BACKENDS

    sp = _subcommands()[command]
    helps = {a.option_strings[0]: a.help for a in sp._actions if a.option_strings}
    assert all(name in helps["--arm"] for name in ARM_BACKENDS), helps["--arm"]
    assert all(name in helps["--emg"] for name in EMG_BACKENDS), helps["--emg"]


def test_run_help_lists_the_rate_and_its_default(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "control rate, Hz" in out and "default 1000" in out and "sim, touch" in out


# ---------------------------------------------------------------- 5. no PyBullet banner

def test_synth_prints_no_pybullet_banner(tmp_path: Path) -> None:
    import subprocess
    import sys

    code = "import sys; from reflexd.daemon.cli.commands import main; sys.exit(main(sys.argv[1:]))"
    r = subprocess.run([sys.executable, "-c", code, "synth", "--out", str(tmp_path / "d"), "--trials", "1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "pybullet build time" not in r.stdout + r.stderr
    assert "wrote 13 synthetic recordings" in r.stdout
    # the import is what printed it: a plain import still does (so the test can fail)
    plain = subprocess.run([sys.executable, "-c", "import pybullet"], capture_output=True, text=True,
                           timeout=60)
    assert "pybullet build time" in plain.stdout + plain.stderr


def test_only_the_banner_is_dropped(capfd) -> None:
    import os

    from reflexd.sim_backend.pybullet_import import _without_banner

    with _without_banner(2, __import__("sys").stderr):
        os.write(2, b"pybullet build time: Jan 1 2000\nsomething went wrong\n")
    err = capfd.readouterr().err
    assert "something went wrong" in err and "pybullet build time" not in err


# ---------------------------------------------------------------- 6. progress bars, quiet off a terminal

class _Terminal:
    """A text stream that says it is a terminal, and keeps what is written to it."""

    def __init__(self) -> None:
        self.text = ""

    def write(self, s: str) -> int:
        self.text += s
        return len(s)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return True


def test_a_bar_is_drawn_only_on_a_terminal() -> None:
    import io

    from reflexd.daemon.cli.progress import progress

    pipe = io.StringIO()
    assert list(progress(range(7), desc="reading", file=pipe)) == list(range(7))
    assert pipe.getvalue() == ""
    term = _Terminal()
    assert list(progress(range(7), desc="reading", file=term)) == list(range(7))
    assert "reading:" in term.text and "/7 [" in term.text  # the same call draws on a terminal


def test_synth_and_learn_print_no_bar_when_stderr_is_not_a_terminal(tmp_path: Path) -> None:
    import subprocess
    import sys

    code = "import sys; from reflexd.daemon.cli.commands import main; sys.exit(main(sys.argv[1:]))"
    out = tmp_path / "d"
    for argv in (["synth", "--out", str(out), "--trials", "1"],
                 ["learn", str(out), "-o", str(tmp_path / "s.json")]):
        r = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        assert "%|" not in r.stderr and "recording/s" not in r.stderr and "\r" not in r.stderr, r.stderr
        assert "%|" not in r.stdout


# ---------------------------------------------------------------- 7. reflexd plot and the figures

@pytest.fixture(scope="module")
def short_run_log(skill_path: Path, tmp_path_factory) -> Path:
    log = tmp_path_factory.mktemp("plot") / "run.mcap"
    assert main(["run", "--skill", str(skill_path), "--start", "4,6,0.5", "--goal", "18,4,0.5",
                 "--obstacle", "10,5,4", "--strategy", "left-forward", "--unit", "cm", "--no-socket",
                 "--emg", "none", "--duration-s", "0.5", "--log", str(log)]) == 0
    return log


def _png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_draws_a_run_log(short_run_log: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run.png"
    assert main(["plot", str(short_run_log), "--out", str(out)]) == 0
    assert _png(out) and str(out) in capsys.readouterr().out


def test_plot_draws_a_recording(tmp_path: Path, skill_path: Path) -> None:
    assert main(["synth", "--out", str(tmp_path / "d"), "--trials", "1"]) == 0
    rec = tmp_path / "d" / "long-tall-left-000.mcap"
    assert main(["plot", str(rec)]) == 0  # default: next to it
    assert _png(rec.with_suffix(".png"))
    out = tmp_path / "with-skill.png"
    assert main(["plot", str(rec), "--skill", str(skill_path), "-o", str(out)]) == 0 and _png(out)


def test_plot_refuses_what_it_cannot_draw(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file")
    assert main(["plot", str(bad)]) == 2
    assert "x.mcap" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "missing.mcap")]) == 2


def _unlabelled(fig) -> list[str]:
    return [ax.get_title() or "?" for ax in fig.axes if not (ax.get_xlabel() and ax.get_ylabel())]


def test_the_run_figure_is_labelled_and_shows_the_task(short_run_log: Path) -> None:
    import matplotlib.pyplot as plt

    from reflexd.daemon.cli.plots import read_run_log, run_figure

    log = read_run_log(short_run_log)
    assert log["obstacles_m"].tolist() == [[0.1, 0.05, 0.04]]  # from the logged [task]
    fig = run_figure(log)
    try:
        assert len(fig.axes) == 6 and not _unlabelled(fig)  # no inset: every axes is a panel
        path_ax = fig.axes[0]
        labels = path_ax.get_legend_handles_labels()[1]
        assert {"planned", "real", "start", "goal"} <= set(labels)
        assert any(lab.startswith("obstacle") for lab in labels)
        hist = fig.axes[5]
        assert hist.get_yscale() == "log" and hist.get_xscale() == "log"
    finally:
        plt.close(fig)


def test_the_generalization_figure_is_labelled_and_shows_the_lateral_clearance(learned_skill) -> None:
    import matplotlib.pyplot as plt
    import numpy as np

    from reflexd.daemon.cli.plots import generalization_figure
    from reflexd.skills.generalize import generalize

    obstacle = np.array([0.10, 0.05, 0.04])
    g = generalize(learned_skill, np.array([0.04, 0.06, 0.0]), np.array([0.18, 0.04, 0.0]), obstacle, 0.9)
    fig = generalization_figure(learned_skill, g, obstacle)
    try:
        assert not _unlabelled(fig)  # the learning curve's y axis too
        side = fig.axes[1]
        assert "lateral" in side.get_xlabel()
    finally:
        plt.close(fig)
