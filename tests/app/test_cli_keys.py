"""`irc keys create | list | rotate | revoke` on SQLite and PostgreSQL: the table and its JSON, a
rotation printing the new key once on the last line, refusals as one line with exit status 2. The
commands run in-process (app.cli.main, as tests/app/client/test_commands.py runs the client's);
one runs as a real process, for its exit status and its stderr."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from app.cli import main
from app.core.settings import get_settings
from tests.helpers.processes import IRC


@pytest.fixture
def irc(monkeypatch, tmp_path, database_url, capsys):
    """irc(*argv) → (exit status, stdout, stderr) of `irc keys …` on the test's database."""
    monkeypatch.setenv("IRC_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("IRC_DATABASE_URL", database_url)
    get_settings.cache_clear()
    capsys.readouterr()

    def run(*argv: str) -> tuple[int, str, str]:
        code = main(["keys", *argv])
        out = capsys.readouterr()
        return code, out.out, out.err

    yield run
    get_settings.cache_clear()


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_create_list_rotate_revoke(irc):
    code, out, _ = irc("create", "--lab", "lab-a", "--admin")
    assert code == 0
    key = out.strip().splitlines()[-1]
    key_id = key.split("_", 2)[1]
    code, out, err = irc("rotate", key_id, "--grace", "2h")
    assert code == 0 and "stays valid until" in err
    new = out.strip().splitlines()[-1]
    new_id = new.split("_", 2)[1]
    assert new.startswith("irc_") and new_id != key_id
    code, out, _ = irc("list")
    header, *rows = out.strip().splitlines()
    assert header.split()[:4] == ["KEY", "ID", "LAB", "ADMIN"]
    assert [r.split()[:4] for r in rows] == [[key_id, "lab-a", "yes", "expiring"], [new_id, "lab-a", "yes", "active"]]
    assert rows[0].split()[-1] == new_id  # replaced by
    for presented in (key, new):
        assert presented.split("_", 2)[2] not in out
    code, out, _ = irc("revoke", new_id)
    assert code == 0 and f"revoked key {new_id} of lab 'lab-a'" in out
    code, out, _ = irc("list", "--lab", "lab-a", "--json")
    listed = {k["key_id"]: k for k in json.loads(out)["items"]}
    assert listed[new_id]["status"] == "revoked" and listed[key_id]["replaced_by"] == new_id
    assert listed[key_id]["expires_at"] is not None and "key" not in listed[key_id]
    assert key.split("_", 2)[2] not in out and new.split("_", 2)[2] not in out


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (("revoke", "0123456789abcdef"), "no API key '0123456789abcdef'"),
        (("rotate", "not-a-key"), "no API key 'not-a-key'"),
        (("list", "--lab", "lab-nope"), "no lab named 'lab-nope'"),
    ],
)
def test_unknown_keys_and_labs_are_one_line_and_exit_2(irc, argv, says):
    code, out, err = irc(*argv)
    assert code == 2 and out == "" and says in _one_line(err)


def test_refused_rotations_and_revocations_are_one_line_and_exit_2(irc):
    key_id = irc("create", "--lab", "lab-a")[1].strip().split("_", 2)[1]
    for grace, says in (("1y", "use seconds, or a number with s, m, h or d"), ("40d", "over the longest grace")):
        code, _, err = irc("rotate", key_id, "--grace", grace)
        assert code == 2 and says in _one_line(err)
    assert irc("revoke", key_id)[0] == 0
    code, _, err = irc("revoke", key_id)
    assert code == 2 and "already revoked" in _one_line(err)
    code, out, err = irc("rotate", key_id)
    assert code == 2 and out == "" and "is revoked" in _one_line(err)


def test_a_rotation_takes_the_grace_setting_by_default(irc, monkeypatch):
    monkeypatch.setenv("IRC_KEY_ROTATION_GRACE_SECONDS", "0")
    get_settings.cache_clear()
    key_id = irc("create", "--lab", "lab-a")[1].strip().split("_", 2)[1]
    assert irc("rotate", key_id)[0] == 0
    code, out, _ = irc("list", "--json")
    assert {k["key_id"]: k["status"] for k in json.loads(out)["items"]}[key_id] == "expired"  # no grace at all


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_refusal_is_one_line_and_exit_2_from_the_real_command(tmp_path, database_url):
    env = {**os.environ, "IRC_HOME": str(tmp_path / "home"), "IRC_DATABASE_URL": database_url}
    run = subprocess.run(
        [IRC, "keys", "revoke", "0123456789abcdef"], env=env, capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 2 and run.stdout == ""
    assert _one_line(run.stderr) == "irc: error: no API key '0123456789abcdef'"
