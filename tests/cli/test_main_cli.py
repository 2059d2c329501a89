"""``llampc`` itself: no command prints the help; every option of every command is in the README."""

import re
from pathlib import Path

import pytest

from llampc.cli.main import COMMANDS, main

README = Path(__file__).resolve().parents[2] / "README.md"


def help_text(capsys, monkeypatch, *argv) -> str:
    """The ``--help`` output of ``llampc ARGV`` (unwrapped: one line per option)."""
    monkeypatch.setenv("COLUMNS", "1000")
    assert main([*argv, "--help"]) == 0
    return capsys.readouterr().out


def long_options(text: str) -> list[str]:
    """The ``--options`` of an argparse help text's option lines (``  -x, --long METAVAR  help``)."""
    out = []
    for line in text.splitlines():
        m = re.match(r"^  (-[^ ].*?)(?:  |$)", line)
        if m:
            out += [o.split()[0] for o in m.group(1).split(", ") if o.startswith("--")]
    return [o for o in out if o != "--help"]


def readme_synopsis() -> dict[str, str]:
    """``{command: its lines of the synopsis}`` from the README's "Command line" section."""
    section = README.read_text().split("## Command line", 1)[1]
    block = section.split("```text\n", 1)[1].split("```", 1)[0]
    per_command, current = {}, None
    for line in block.splitlines():
        if line.startswith("llampc"):
            words = line.split()
            current = words[1] if len(words) > 1 and not words[1].startswith("-") else ""
        per_command[current] = per_command.get(current, "") + " " + line
    return per_command


def test_no_command_prints_the_help_and_runs_nothing(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main([]) == 2
    out = capsys.readouterr().out
    assert out.startswith("usage: llampc") and all(c in out for c in COMMANDS)
    assert list(tmp_path.iterdir()) == []                     # no runs/ folder: no race started


def test_track_without_an_action_prints_its_help(capsys):
    assert main(["track"]) == 0
    assert "list" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [[], *([c] for c in COMMANDS), ["track", "list"], ["track", "show"],
                                  ["track", "plot"]], ids=lambda a: " ".join(a) or "llampc")
def test_every_option_is_in_the_readme_synopsis(capsys, monkeypatch, argv):
    options = long_options(help_text(capsys, monkeypatch, *argv))
    if argv in (["race"], ["bench"], ["reproduce"], ["track", "plot"]):
        assert len(options) >= 2, "no options parsed from the help text"
    synopsis = readme_synopsis()[argv[0] if argv else ""]
    missing = [o for o in options if not re.search(re.escape(o) + r"(?![-\w])", synopsis)]
    assert not missing, f"README 'Command line' synopsis lacks {missing} of llampc {' '.join(argv)}"
