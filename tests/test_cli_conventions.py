"""The command line's conventions: ``--version``, defaults in ``--help``, progress bars on a
terminal only, ``track``'s exit status 3, output folders that follow the umask."""

from __future__ import annotations

import json
import os
import pty
import re
import stat
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

from services.media.files import current_umask, write_folder

ROOT = Path(__file__).resolve().parents[1]
HELIXLAB = Path(sys.executable).with_name("helixlab")
SHORT = ("--duration-s", "1.5", "--size", "320x240")


def helixlab(*args, umask: int | None = None, **kwargs) -> subprocess.CompletedProcess:
    def preexec() -> None:
        if umask is not None:
            os.umask(umask)

    return subprocess.run(
        [str(HELIXLAB), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
        preexec_fn=preexec,
        **kwargs,
    )


def on_a_terminal(*args) -> tuple[int, str, str]:
    """Run with stderr on a pseudo-terminal: (exit status, stdout, what the terminal got)."""
    controller, terminal = pty.openpty()
    process = subprocess.Popen(
        [str(HELIXLAB), *map(str, args)], stdout=subprocess.PIPE, stderr=terminal
    )
    os.close(terminal)
    seen = b""
    while True:
        try:
            chunk = os.read(controller, 65536)
        except OSError:  # EIO: the child closed its end
            break
        if not chunk:
            break
        seen += chunk
    stdout = process.stdout.read().decode()
    process.stdout.close()
    process.wait(600)
    os.close(controller)
    return process.returncode, stdout, seen.decode(errors="replace")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("conventions")
    code, _, terminal = on_a_terminal(
        "synth", "--outer-diameter-mm", "17", "--voltage-v", "1.5", "--out", root / "run", *SHORT
    )
    assert code == 0, terminal
    return root / "run", terminal


def git_head() -> str:
    return subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True
    ).stdout.strip()


def test_version_is_the_package_and_the_commit():
    result = helixlab("--version")
    assert result.returncode == 0, result.stderr
    match = re.fullmatch(
        r"helixlab (\S+) \(commit ([0-9a-f]{40}(\+dirty)?|unknown)\)\n", result.stdout
    )
    assert match, result.stdout
    assert match[1] == metadata.version("helixlab")
    if (ROOT / ".git").exists():
        assert match[2].removesuffix("+dirty") == git_head()
    from services.version import version_line

    assert result.stdout.strip() == version_line()


def test_the_provenance_records_the_same_commit():
    from services.jobs.run import library_versions
    from services.version import commit

    assert library_versions()["helixlab commit"] == commit()


@pytest.fixture(autouse=True)
def wide_help(monkeypatch):
    # wide enough that argparse does not break "fixed-length" at its hyphen
    monkeypatch.setenv("COLUMNS", "200")


def subcommand_help(name: str) -> str:
    from services.cli import build_parser

    commands = build_parser()._subparsers._group_actions[0].choices
    return " ".join(commands[name].format_help().split())  # argparse wraps lines anywhere


@pytest.mark.parametrize(
    "command, shown",
    [
        ("model", ["(default: fixed-length)", "(default: 60)"]),
        ("synth", ["(default: marker)", "(default: 11.0)", "(default: 30.0)", "(default: 0)"]),
        ("serve", ["(default: 127.0.0.1)", "(default: 8000)"]),
        ("demo", ["(default: http://127.0.0.1:8000)", "(default: 6.0)"]),
        ("track", ["Exit status 3"]),
        ("submit", ["(default: $HELIXLAB_URL)", "(default: $HELIXLAB_TOKEN)", "3 when"]),
    ],
)
def test_help_shows_the_defaults(command, shown):
    text = subcommand_help(command)
    for default in shown:
        assert default in text
    assert "(default: None)" not in text and "(default: False)" not in text


def test_help_is_what_the_command_prints_and_cites_no_spec():
    result = helixlab("model", "--help")
    assert result.returncode == 0, result.stderr
    assert " ".join(result.stdout.split()) == subcommand_help("model")
    from services.cli import build_parser

    parser = build_parser()
    assert "SPEC" not in parser.format_help()
    for name, sub in parser._subparsers._group_actions[0].choices.items():
        assert "SPEC" not in sub.format_help(), name


def test_help_answers_without_the_science_or_the_database():
    """``helixlab --help`` imports the command line alone: its other commands' modules (numpy,
    OpenCV, SQLAlchemy behind them) only when one of theirs runs (issue 14)."""
    code = (
        "import sys; from services import cli; code = cli.main(['--help']); "
        "heavy = [m for m in ('numpy', 'cv2', 'sqlalchemy', 'pydantic', 'services.cli.synth', "
        "'services.cli.service') if m in sys.modules]; print(code, heavy)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.stdout.strip().splitlines()[-1] == "0 []", result.stdout + result.stderr
    # a command of a lazy module still has its options and help
    assert "--conditions" in subcommand_help("synth")


#: what the BLAS libraries read their thread counts from (services.blas)
BLAS_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
#: a process that notes the BLAS variables as NumPy starts to load, after importing
#: services.blas (which sets nothing) and running ``helixlab <argv>``
AS_NUMPY_LOADS = """
import os, sys
import services.blas
names = services.blas.VARIABLES
imported = [os.environ.get(name) for name in names]
seen = []

class Watch:
    def find_spec(self, name, path=None, target=None):
        if name == "numpy" and not seen:
            seen.append([os.environ.get(name) for name in names])

sys.meta_path.insert(0, Watch())
from services import cli
cli.main(sys.argv[1:])
import numpy
print(imported, seen)
"""


@pytest.mark.parametrize(
    ("argv", "given", "expected"),
    [
        (["serve", "--help"], {}, ["1", "1", "1"]),
        (["worker", "--help"], {"OPENBLAS_NUM_THREADS": "4"}, ["4", "1", "1"]),
        (["track", "--help"], {}, [None, None, None]),
    ],
)
def test_the_service_commands_ask_for_one_blas_thread_before_numpy_loads(argv, given, expected):
    """serve and worker (the service's commands) set the BLAS libraries' thread counts, where
    the environment gives none, before anything loads NumPy, which reads them only then; a
    count the environment gives stands, a local command such as track is left alone, and
    importing services.blas sets nothing."""
    env = {k: v for k, v in os.environ.items() if k not in BLAS_VARIABLES} | given
    result = subprocess.run(
        [sys.executable, "-c", AS_NUMPY_LOADS, *argv], capture_output=True, text=True, env=env
    )
    assert result.returncode == 0, result.stderr
    imported = [given.get(name) for name in BLAS_VARIABLES]
    assert result.stdout.strip().splitlines()[-1] == f"{imported} {[expected]}", result.stdout


def test_the_listed_commands_say_what_their_modules_say():
    from pipeline.kinematics import MODELS
    from services import cli

    assert cli.MODELS == MODELS
    commands = cli.build_parser()._subparsers._group_actions[0]
    lines = {action.dest: action.help for action in commands._choices_actions}
    bare = cli.build_parser(None)._subparsers._group_actions[0]
    listed = {action.dest: action.help for action in bare._choices_actions}
    assert listed == lines
    for helps in cli.LAZY_COMMANDS.values():
        for name, line in helps.items():
            assert lines[name] == line, name


def test_synth_draws_a_bar_on_a_terminal_only(run):
    _, terminal = run
    assert "synth side [" in terminal and "synth iso [" in terminal
    assert re.search(r"\r\S.* \[#*\.*\] +\d+%", terminal)
    # a pipe gets the command's own lines and nothing else
    quiet = helixlab(
        "synth",
        "--outer-diameter-mm",
        "17",
        "--voltage-v",
        "1.5",
        "--out",
        run[0].parent / "quiet",
        *SHORT,
    )
    assert quiet.returncode == 0 and quiet.stderr == ""


def test_track_exits_3_when_the_gates_fail_and_writes_its_outputs(run, tmp_path):
    folder, _ = run
    metadata = json.loads((folder / "metadata.json").read_text())
    # the iso camera 10 mm from where it was: tens of pixels, more than the run can refine away
    metadata["cameras"]["iso"]["t"][0] += 10.0
    (tmp_path / "moved.json").write_text(json.dumps(metadata))
    code, stdout, terminal = on_a_terminal(
        "track",
        "--side",
        folder / "side.mp4",
        "--iso",
        folder / "iso.mp4",
        "--metadata",
        tmp_path / "moved.json",
        "--out",
        tmp_path / "out",
    )
    assert code == 3, terminal
    assert "quality failed: reprojection RMS" in stdout
    assert "track side + iso [" in terminal
    track = json.loads((tmp_path / "out" / "track.json").read_text())
    assert not track["quality"]["passed"]
    assert (tmp_path / "out" / "track.csv").is_file()

    good = helixlab(
        "track",
        "--side",
        folder / "side.mp4",
        "--iso",
        folder / "iso.mp4",
        "--metadata",
        folder / "metadata.json",
        "--out",
        tmp_path / "good",
    )
    assert good.returncode == 0, good.stderr
    assert good.stderr == ""


@pytest.mark.parametrize("umask, mode", [(0o022, 0o755), (0o027, 0o750), (0o002, 0o775)])
def test_output_folders_follow_the_umask(tmp_path, umask, mode):
    result = helixlab(
        "model",
        "--actuator",
        ROOT / "examples" / "17mm" / "actuator.json",
        "--tip",
        ROOT / "examples" / "17mm" / "tip.csv",
        "--out",
        tmp_path / "model",
        umask=umask,
    )
    assert result.returncode == 0, result.stderr
    assert stat.S_IMODE((tmp_path / "model").stat().st_mode) == mode
    assert stat.S_IMODE(next((tmp_path / "model").iterdir()).stat().st_mode) == mode & 0o666


def test_write_folder_and_synth_folders_follow_the_umask(run, tmp_path):
    folder, _ = run
    # synth ran with this process's umask
    assert stat.S_IMODE(folder.stat().st_mode) == 0o777 & ~current_umask()
    previous = os.umask(0o022)
    try:
        write_folder(tmp_path / "out", {"a.txt": b"a"})
    finally:
        os.umask(previous)
    assert stat.S_IMODE((tmp_path / "out").stat().st_mode) == 0o755
