"""mjdrift as a user gets it: the wheel built from this checkout, installed with its
dependencies into a fresh virtual environment, run as ``mjdrift <command>`` from a directory
outside the checkout (data from the package, outputs in the current directory, nothing written
into the installed package); and the ``mjdrift`` dispatcher and the old script front ends.

The wheel test takes about 1.5 min here (build 5 s, install about 70 s with pip's cache warm,
two short runs)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from mjdrift.cli import main as cli_main

ROOT = Path(__file__).resolve().parent.parent
COMMANDS = ("run", "calibrate", "identify", "evaluate", "compare", "robustness", "ablation",
            "benchmark", "sweep", "train_rl")


def _run(cmd, *, cwd=None, env=None, timeout=600):
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=timeout)


def _check(proc):
    assert proc.returncode == 0, (proc.args, proc.stdout[-3000:], proc.stderr[-3000:])
    return proc


def _one_line_error(proc, *fragments):
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


# ------------------------------------------------------------------ the dispatcher, in-process

def test_help_lists_every_command(capsys):
    assert cli_main.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: mjdrift <command>")
    listed = [line.split()[0] for line in out.splitlines() if line.startswith("  ")
              and not line.strip().startswith("-")]
    assert listed == list(COMMANDS)
    assert set(cli_main.COMMANDS) == set(COMMANDS)


def test_version(capsys):
    assert cli_main.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"mjdrift {cli_main.version()}"


@pytest.mark.parametrize("argv, fragments", [
    (["drive"], ("unknown command 'drive'", "run, calibrate")),
    (["runn"], ("unknown command 'runn'", "did you mean 'run'")),
    ([], ("no command given",)),
    (["--bogus"], ("unknown option --bogus",)),
    (["help", "nope"], ("unknown command 'nope'",)),
])
def test_bad_command_is_one_line(capsys, argv, fragments):
    assert cli_main.main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mjdrift: error: "), captured.err
    for fragment in fragments:
        assert fragment in lines[0]


def test_subcommand_errors_name_the_command(capsys):
    assert cli_main.main(["run", "circle", "--laps", "0"]) == 2
    assert capsys.readouterr().err.strip() == ("mjdrift run: error: --laps must be >= 1 and at "
                                               "most 1000, got 0")
    assert cli_main.main(["evaluate", "--trials", "0"]) == 2
    assert capsys.readouterr().err.startswith("mjdrift evaluate: error: --trials must be "
                                              "between 1 and")


def test_subcommand_help_names_the_command(capsys):
    with pytest.raises(SystemExit) as exc:
        cli_main.main(["calibrate", "--help"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.startswith("usage: mjdrift calibrate")


@pytest.mark.parametrize("script, args, fragment", [
    ("run_task.py", ("circle", "--laps", "0"), "run_task.py: error: --laps must be >= 1"),
    ("compare_baselines.py", ("--laps", "0"), "compare_baselines.py: error: --laps"),
    ("calibrate.py", ("--workers", "0"), "calibrate.py: error: --workers must be between 1 and 64"),
])
def test_old_scripts_still_work(script, args, fragment):
    _one_line_error(_run([sys.executable, ROOT / "scripts" / script, *args], timeout=120),
                    fragment)


# ------------------------------------------------------------------ the wheel, installed

def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*"))}


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(wheel, venv, site-packages/mjdrift, a clean environment) of a fresh install; the
    environment (1.5 GB) is deleted afterwards."""
    base = tmp_path_factory.mktemp("wheel")
    dist = base / "dist"
    _check(_run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", dist, ROOT],
                timeout=600))
    (wheel,) = dist.glob("mjdrift-*.whl")
    venv = base / "venv"
    _check(_run([sys.executable, "-m", "venv", venv], timeout=300))
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME", "PYTHONSTARTUP")}
    _check(_run([venv / "bin" / "python", "-m", "pip", "install", "-q",
                 "--disable-pip-version-check", wheel], env=env, timeout=1500))
    site = _check(_run([venv / "bin" / "python", "-c",
                        "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                       env=env)).stdout.strip()
    package = Path(site) / "mjdrift"
    assert package.is_dir()
    yield wheel, venv, package, env
    shutil.rmtree(base, ignore_errors=True)


def test_wheel_contents(installed):
    wheel = installed[0]
    names = zipfile.ZipFile(wheel).namelist()
    for name in ("mjdrift/cli/main.py", "mjdrift/cli/run.py", "mjdrift/config/params.toml",
                 "mjdrift/config/tasks/figure8.toml", "mjdrift/_data/models/rc_car.xml",
                 "mjdrift/_data/models/scene.xml", "mjdrift/_data/primitives/manifest.json",
                 "mjdrift/_data/primitives/friction_0.8/manifest.json",
                 "mjdrift-0.1.0.dist-info/licenses/LICENSE"):
        assert name in names, name
    assert any(n.startswith("mjdrift/_data/primitives/real/") for n in names)
    # Every library's lookup table ships (the real-time reference), and nothing of an
    # unfinished build.
    tables = ("mjdrift/_data/primitives/table/", "mjdrift/_data/primitives/friction_0.8/table/",
              "mjdrift/_data/primitives/friction_1.2/table/")
    for shipped in tables:
        assert sorted(n for n in names if n.startswith(shipped)) == [
            shipped + f for f in ("README.md", "ccw_to_cw.npz", "cw_to_ccw.npz", "table.json")]
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")
                or ("/table/" in n and not n.startswith(tables)) or ".partial" in n
                or n.startswith(("models/", "primitives/", "scripts/", "tests/"))]
    entry_points = zipfile.ZipFile(wheel).read("mjdrift-0.1.0.dist-info/entry_points.txt")
    assert b"mjdrift = mjdrift.cli.main:main" in entry_points


def test_installed_copy_runs_outside_the_checkout(installed, tmp_path):
    _, venv, package, env = installed
    mjdrift = venv / "bin" / "mjdrift"
    work = tmp_path / "elsewhere"
    work.mkdir()
    where = _check(_run([venv / "bin" / "python", "-c",
                         "import mjdrift.resources as r; print(r.is_installed_copy()); "
                         "print(r.models_dir()); print(r.shipped_library_dir()); "
                         "print(r.default_calibration_out()); "
                         "from mjdrift.datadriven.table_cache import table_for; "
                         "print(table_for().directory)"], cwd=work, env=env))
    copy, models, library, calibration_out, table = where.stdout.split("\n")[:5]
    assert copy == "True"
    assert Path(models).is_relative_to(package) and Path(library).is_relative_to(package)
    assert not Path(calibration_out).is_relative_to(package.parent)
    assert Path(table) == Path(library) / "table"  # the shipped table, no build at first use

    help_text = _check(_run([mjdrift, "--help"], cwd=work, env=env)).stdout
    for command in COMMANDS:
        assert f"\n  {command} " in help_text, command
    assert _check(_run([mjdrift, "calibrate", "--help"], cwd=work, env=env)).stdout.startswith(
        "usage: mjdrift calibrate")
    _one_line_error(_run([mjdrift, "nosuch"], cwd=work, env=env), "unknown command 'nosuch'")

    before = _snapshot(package)
    for out, args in (("circle_run", ["circle"]),
                      ("figure8_run", ["figure8", "--reference", "nearest"])):
        proc = _check(_run([mjdrift, "run", *args, "--laps", "1", "--quiet", "--out", out],
                           cwd=work, env=env, timeout=600))
        summary = json.loads((work / out / "summary.json").read_text())
        assert summary["bounded"] is True, (summary["failure"], proc.stdout)
        assert summary["laps_completed"] == 1
        assert summary["config"]["command_line"][:2] == ["mjdrift", "run"]
        assert "bounded; outputs in" in proc.stdout
    assert _snapshot(package) == before, "a run wrote into the installed package"
    assert sorted(p.name for p in work.iterdir()) == ["circle_run", "figure8_run"]
