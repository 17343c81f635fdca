"""The client's commands in-process (app.cli.main): flags, the errors raised before anything is
sent, and a server that is not there. Against a real server: test_against_server.py."""

from __future__ import annotations

import argparse

import pytest

from app.cli import main
from app.client.commands import add_commands, fit_options
from tests.helpers.api import free_port


@pytest.fixture
def no_env(monkeypatch):
    monkeypatch.delenv("IRC_URL", raising=False)
    monkeypatch.delenv("IRC_API_KEY", raising=False)


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("irc: error: ")
    return lines[0]


def _parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="irc")
    add_commands(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(list(argv))


def test_fit_remote_flags_become_the_fit_options():
    args = _parse(
        "fit-remote",
        "d1",
        "--fix",
        "action_cost_w=0.05",
        "--fix",
        "gain_w = 1.5",
        "--starts",
        "1",
        "--particles",
        "8",
        "--max-iterations",
        "2",
        "--optimizer",
        "adam",
        "--seed",
        "4",
        "--no-report",
        "--options",
        '{"refine_iterations": 0, "particles": 99, "fixed": {"gain_v": 2}}',
    )
    assert fit_options(args) == {
        "refine_iterations": 0,
        "particles": 8,
        "starts": 1,
        "max_iterations": 2,
        "optimizer": "adam",
        "seed": 4,
        "report": False,
        "fixed": {"gain_v": 2, "action_cost_w": 0.05, "gain_w": 1.5},
    }
    assert fit_options(_parse("fit-remote", "d1")) == {}  # the server's defaults
    assert _parse("fit-remote", "d1").ensemble == "firefly@default"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["fit-remote", "d1", "--fix", "gain_v"], "--fix expects NAME=VALUE, got 'gain_v'"),
        (["fit-remote", "d1", "--fix", "gain_v=fast"], "--fix expects NAME=VALUE"),
        (["fit-remote", "d1", "--options", "{nope"], "--options is not valid JSON"),
        (["upload", "x.csv", "--meta", "[1, 2]"], "--meta must be a JSON object"),
        (["upload", "x.csv", "--meta", "@/nonexistent/meta.json"], "--meta @/nonexistent/meta.json"),
    ],
)
def test_bad_flags_are_one_line_and_exit_2(capsys, argv, message):
    assert main([*argv, "--key", "k", "--url", f"http://127.0.0.1:{free_port()}"]) == 2
    assert message in _one_error_line(capsys)


def test_no_key_is_one_line_naming_the_flag_and_the_variable(capsys, no_env):
    assert main(["result", "f1"]) == 2
    line = _one_error_line(capsys)
    assert "--key" in line and "IRC_API_KEY" in line


def test_no_server_is_one_line_and_exit_2(capsys, monkeypatch, no_env):
    port = free_port()
    monkeypatch.setenv("IRC_URL", f"http://127.0.0.1:{port}")  # the variables stand in for the flags
    monkeypatch.setenv("IRC_API_KEY", "irc_0123456789abcdef_x")
    for argv in (["result", "f1"], ["fit-remote", "d1", "--wait"], ["report", "f1", "--out", "r.html"]):
        assert main(argv) == 2
        line = _one_error_line(capsys)
        assert f"cannot reach http://127.0.0.1:{port}" in line and "is the server running" in line


def test_upload_of_a_missing_file_is_one_line(capsys, tmp_path):
    assert main(["upload", str(tmp_path / "nope.csv"), "--key", "k", "--url", "http://127.0.0.1:1"]) == 2
    assert "nope.csv: No such file or directory" in _one_error_line(capsys)


def test_the_local_commands_are_unchanged():
    from models.cli import build_parser

    parser = build_parser()
    fit = parser.parse_args(["fit", "x.csv", "--json", "--fix", "gain_v=1", "--particles", "8"])
    assert fit.command == "fit" and fit.json and fit.fix == ["gain_v=1"]
