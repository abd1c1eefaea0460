"""One CLI style for every ``prob3d-*`` console script (issue 14, item 3): nerfstudio's vocabulary, tyro subcommands
for ``prob3d-manipulate``, the one shared ``main()`` helper, and progress bars that survive a captured stdout."""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

import pytest

from prob3d_plugins.common.errors import Prob3dError
from prob3d_plugins.scripts.cli import BAD_INPUT_STATUS, CLIError, check_load_config, run_tool

REPO = Path(__file__).resolve().parents[1]


def _console_scripts() -> dict[str, str]:
    """``[project.scripts]`` of pyproject.toml (read by hand: ``tomllib`` needs Python 3.11, we support 3.10)."""
    text = (REPO / "pyproject.toml").read_text()
    section = re.search(r"^\[project\.scripts\]\n(.*?)(?=^\[|\Z)", text, re.S | re.M)
    assert section is not None, "pyproject.toml has no [project.scripts]"
    return dict(re.findall(r'^([\w-]+)\s*=\s*"([^"]+)"', section.group(1), re.M))


SCRIPTS = _console_scripts()

HELP = {
    # console script: (argv that shows the options, flags its help must name)
    "prob3d-make-scene": (["static", "--help"], ["--output-dir"]),
    "prob3d-kplanes": (["decompose", "--help"], ["--load-config", "--output-dir"]),
    "prob3d-train-cube-prior": (["--help"], ["--output-dir"]),
    "prob3d-process-two-videos": (["--help"], ["--output-dir"]),
    "prob3d-pseudo-gt": (["--help"], ["--load-config"]),
    "prob3d-eval-protocol": (["--help"], ["--load-config", "--output-path", "--render-output-path"]),
    "prob3d-eval-table": (["--help"], ["--output-path"]),
    "prob3d-manipulate": (["transform", "--help"], ["--load-config", "--output-dir"]),
    "prob3d-train-latent-prior": (["--help"], ["--load-config", "--output-dir"]),
    "prob3d-posterior": (["--help"], ["--load-config", "--output-dir"]),
    "prob3d-uncertainty": (["--help"], ["--load-config", "--output-path"]),
    "prob3d-uncertainty-render": (["--help"], ["--load-config", "--output-dir"]),
    "prob3d-uncertainty-clean": (["--help"], ["--load-config", "--output-dir"]),
}
"""Every console script of pyproject.toml; those that read a trained run name ``--load-config``."""

OLD_SPELLINGS = re.compile(r"--out\b(?!put)|--output(?![-\w])|\bCONFIG TASK\b")
"""Flags of the old style (``--out``, ``--output``, a positional ``CONFIG``)."""


def test_every_console_script_is_listed():
    assert set(SCRIPTS) == set(HELP), "add the new console script to HELP with the flags its --help must show"


def _help(name: str, argv: list[str], monkeypatch, capsys) -> str:
    module, func = SCRIPTS[name].split(":")
    entrypoint = getattr(importlib.import_module(module), func)
    monkeypatch.setattr(sys, "argv", [name, *argv])
    monkeypatch.setenv("COLUMNS", "200")
    with pytest.raises(SystemExit) as exit_info:
        entrypoint()
    assert exit_info.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_help_speaks_nerfstudio_vocabulary(name, monkeypatch, capsys):
    argv, flags = HELP[name]
    text = _help(name, argv, monkeypatch, capsys)
    for flag in flags:
        assert re.search(rf"{re.escape(flag)}\b", text), (name, flag)
    assert not OLD_SPELLINGS.search(text), (name, OLD_SPELLINGS.search(text).group(0))
    if name == "prob3d-eval-protocol":  # its per-image arrays: ns-eval's --render-output-path, not --renders
        assert "--renders" not in text


def test_kplanes_time_planes_takes_a_run_too(monkeypatch, capsys):
    text = _help("prob3d-kplanes", ["time-planes", "--help"], monkeypatch, capsys)
    assert "--load-config" in text and "--output-dir" in text


# ---- prob3d-manipulate: tyro subcommands --------------------------------------------------------------------------


def test_manipulate_subcommands_parse(tmp_path):
    from prob3d_plugins.disentangle.manipulate import TASKS, output_dir
    from prob3d_plugins.scripts.manipulate import parse

    config = tmp_path / "run" / "config.yml"
    for name, cls in TASKS.items():
        task = parse([name, "--load-config", str(config), "--max-frames", "3"])
        assert type(task) is cls and task.load_config == config and task.max_frames == 3
        assert output_dir(task) == tmp_path / "run" / "manipulations" / name
    task = parse(["transform", "--load-config", str(config), "--translation", "0.5", "0", "0", "--scale", "2"])
    assert task.translation == (0.5, 0.0, 0.0) and task.scale == 2.0 and task.composite is None
    task = parse(["semantic", "--load-config", str(config), "--prompt", "a red apple", "--output-dir", "x"])
    assert task.prompt == "a red apple" and output_dir(task) == Path("x")


@pytest.mark.parametrize(
    "argv",
    [
        ["remove"],  # --load-config is required
        ["/some/config.yml", "remove"],  # the old positional form
        ["explode", "--load-config", "c.yml"],  # no such task
        ["remove", "--load-config", "c.yml", "--steps", "3"],  # camouflage's option, not remove's
    ],
)
def test_manipulate_rejects_bad_command_lines(argv, capsys):
    from prob3d_plugins.scripts.manipulate import parse

    with pytest.raises(SystemExit) as exit_info:
        parse(argv)
    assert exit_info.value.code == 2


# ---- a bad --load-config: one line, exit status 2 ------------------------------------------------------------------


def _one_line_error(capsys, tool: str, *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"{tool}: error: "), err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


def test_bad_load_config_is_a_one_line_error(tmp_path, capsys):
    from prob3d_plugins.scripts import eval_protocol, kplanes_cli, manipulate, posterior, train_latent_prior

    missing = tmp_path / "nope" / "config.yml"
    cases = [
        ("prob3d-manipulate", manipulate.main, ["remove", "--load-config", str(missing), "--no-progress"]),
        ("prob3d-kplanes", kplanes_cli.main, ["decompose", "--load-config", str(missing)]),
        ("prob3d-eval-protocol", eval_protocol.main, ["--load-config", str(missing)]),
        ("prob3d-train-latent-prior", train_latent_prior.main, ["--load-config", str(missing)]),
        (
            "prob3d-posterior",
            posterior.main,
            ["--load-config", str(missing), "--prior", "p", "--scene", "1", "--observe", "views:k=1"]
            + ["--output-dir", str(tmp_path / "post")],
        ),
    ]
    for tool, main, argv in cases:
        assert main(argv) == BAD_INPUT_STATUS, tool
        err = _one_line_error(capsys, tool, str(missing))
        assert f"--load-config {missing}: not found" in err, err
    # a run folder instead of its config.yml: the error names the file to give
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yml").write_text("x: 1\n")
    assert kplanes_cli.main(["time-planes", "--load-config", str(run)]) == BAD_INPUT_STATUS
    _one_line_error(capsys, "prob3d-kplanes", str(run / "config.yml"))
    assert not (tmp_path / "post").exists()


# ---- the shared helper -----------------------------------------------------------------------------------------------


def test_run_tool_prints_prob3d_errors_as_one_line_and_returns_two(capsys):
    class Oops(Prob3dError):
        pass

    def bad() -> None:
        raise Oops("first line\n  second line")

    assert run_tool("prob3d-x", bad) == 2
    assert capsys.readouterr().err == "prob3d-x: error: first line second line\n"
    assert run_tool("prob3d-x", lambda: None) == 0 and run_tool("prob3d-x", lambda: 3) == 3

    def exists() -> None:
        raise FileExistsError("out.pt exists")

    assert run_tool("prob3d-x", exists, bad_input=(FileExistsError,)) == 2
    assert capsys.readouterr().err == "prob3d-x: error: out.pt exists\n"
    with pytest.raises(FileExistsError):  # not named as bad input: a real failure, with its traceback
        run_tool("prob3d-x", exists)


def test_check_load_config(tmp_path):
    path = tmp_path / "config.yml"
    with pytest.raises(CLIError, match="not found"):
        check_load_config(path)
    with pytest.raises(CLIError, match="is required"):
        check_load_config(None)
    path.write_text("x: 1\n")
    assert check_load_config(path) == path
    with pytest.raises(CLIError, match="a run folder; give its config.yml"):
        check_load_config(tmp_path)


def test_no_script_keeps_its_own_copy_of_the_error_handling():
    """Every script's main() goes through scripts.cli.run_tool (no private try/except/print/return 2)."""
    for path in sorted((REPO / "prob3d_plugins" / "scripts").glob("*.py")):
        if path.name in ("__init__.py", "cli.py"):
            continue
        text = path.read_text()
        assert "run_tool(" in text, path.name
        assert "return 2" not in text and "sys.exit(main" not in text, path.name


# ---- progress bars -----------------------------------------------------------------------------------------------------


def test_progress_bar_without_a_terminal(capsys):
    from prob3d_plugins.common.progress import progress_bar, track

    assert not sys.stdout.isatty()
    assert list(track(range(5), "frames")) == [0, 1, 2, 3, 4]
    assert list(track(iter("ab"), "letters", total=2, enabled=False)) == ["a", "b"]
    with progress_bar(enabled=False) as bar:
        task = bar.add_task("x", total=2)
        bar.advance(task, 2)
    assert capsys.readouterr().out.count("letters") == 0


def test_eval_table_output_path_names_both_files(tmp_path):
    from prob3d_plugins.protocol.tables import table_paths

    for given in ("table", "table.md", "table.csv"):
        assert table_paths(tmp_path / given) == (tmp_path / "table.md", tmp_path / "table.csv")
    assert table_paths(tmp_path / "t.v2") == (tmp_path / "t.v2.md", tmp_path / "t.v2.csv")
