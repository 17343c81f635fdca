"""`irc fit FILE` refuses what an upload to the service refuses, for the same reason: the one-line
message names the row and column the service's problem names (both read by models/data's rules)."""

import pytest

from models.agent.bundle import load_bundle
from models.data.simulate import simulate_dataset


@pytest.fixture(scope="module")
def small_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("fit") / "agent.csv"
    simulate_dataset(load_bundle("default"), {"gain_v": 1.5}, trials=30, seed=8).write_csv(path)
    return path


def _lines(path):
    return [line.split(",") for line in path.read_text().splitlines()]


def _edited(small_csv, tmp_path, name, change):
    rows = _lines(small_csv)
    change(rows)
    out = tmp_path / f"{name}.csv"
    out.write_text("\n".join(",".join(r) for r in rows) + "\n")
    return out


def _cell(column, row, value):
    """Set the cell of `column` on file line `row` (the header is line 1)."""

    def change(rows):
        rows[row - 1][rows[0].index(column)] = value(rows[row - 1][rows[0].index(column)]) if callable(value) else value

    return change


REFUSED = {
    "not-a-number": _cell("x", 6, "abc"),
    "not-finite": _cell("v", 5, "inf"),
    "action-out-of-range": _cell("action_v", 4, "1.5"),
    "kinematics-mismatch": _cell("v", 7, lambda v: f"{float(v) + 0.5:.6g}"),
    "target-moved": _cell("target_y", 5, lambda y: f"{float(y) + 0.3:.6g}"),
    "non-monotone-time": _cell("t", 4, "0"),
    "unknown-column": lambda rows: [r.append("0" if i else "speed") for i, r in enumerate(rows)],
    "missing-column": lambda rows: [r.pop(rows[0].index("w")) for r in rows[::-1]],
    "dt-mismatch": lambda rows: [r.__setitem__(1, f"{float(r[1]) * 2:.6g}") for r in rows[1:]],
    "ragged-row": lambda rows: rows[8].append("1"),
}


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
@pytest.mark.parametrize("code", sorted(REFUSED))
def test_irc_fit_refuses_what_an_upload_refuses_with_the_same_reason(
    code, small_csv, tmp_path, service, lab_key, capsys
):
    from models import cli
    from tests.helpers.api import assert_problem, upload

    bad = _edited(small_csv, tmp_path, code, REFUSED[code])
    problem = assert_problem(upload(service, lab_key, bad.read_bytes(), filename=bad.name), 422, code)
    capsys.readouterr()
    assert cli.main(["fit", str(bad), "--max-iterations", "1"]) == 2
    err = capsys.readouterr().err
    assert err == f"irc: error: {bad}: {problem['detail']}\n", (err, problem)
    where = [f"row {problem['row']}"] if problem.get("row") else []
    where += [f"column {problem['column']}"] if problem.get("column") else []
    assert err.split(": ", 3)[3].startswith(", ".join(where)), err  # the row and column the problem names
