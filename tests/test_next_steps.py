"""The lines that say what to run next run as printed, in a shell whose PATH does not hold
diffhead (a venv not activated), and name commands and flags the parser accepts."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

from optimizer.cli_parser import build_parser
from optimizer.next_steps import after_batch, after_generate, invocation


def _commands(lines: list[str]) -> list[str]:
    return [line.split("#")[0].strip() for line in lines if line.startswith("  ")]


def test_the_invocation_is_what_the_user_can_type_again(tmp_path, monkeypatch):
    program = tmp_path / "venv" / "bin" / "diffhead"
    program.parent.mkdir(parents=True)
    program.write_text("#!/bin/sh\n")
    program.chmod(0o755)
    monkeypatch.setenv("PATH", "/usr/bin:/bin")
    assert invocation(str(program)) == str(program)  # not on PATH: its path
    monkeypatch.chdir(tmp_path)
    assert invocation(str(program)) == "venv/bin/diffhead"  # inside the working folder: relative
    monkeypatch.setenv("PATH", f"{program.parent}:/usr/bin:/bin")
    assert invocation(str(program)) == "diffhead"  # on PATH and the same program: its name
    assert invocation("/somewhere/__main__.py").endswith(" -m optimizer")  # python -m optimizer


def test_the_printed_commands_run_in_a_shell_without_the_venv(tmp_path, monkeypatch):
    bundle = tmp_path / "out" / "red"
    # as the console script started it, from the repository root, PATH without the venv
    script = Path(sys.executable).with_name("diffhead")
    monkeypatch.setattr(sys, "argv", [str(script)])
    monkeypatch.setenv("PATH", "/usr/bin:/bin")
    lines = after_generate(bundle) + after_batch(tmp_path / "out", tmp_path / "out" / "contact.png")
    assert lines[0].startswith("previews: ") and "final.png" in lines[0]
    parser = build_parser()
    for command in _commands(lines):
        words = shlex.split(command.replace("/AVATAR", "/red").replace("/*/", "/red"))
        assert words[0] == str(script.absolute()) or not os.path.isabs(words[0]), words
        parser.parse_args(words[1:])  # a command and flags the parser knows (exits 2 if not)
    # the invocation itself runs as printed in a bare shell
    first = _commands(lines)[0].split(" view ")[0]
    done = subprocess.run(
        f"{first} --help", shell=True, capture_output=True, text=True, env={"PATH": "/usr/bin:/bin"}
    )
    assert done.returncode == 0 and "usage: diffhead" in done.stdout, done.stderr
