"""Schemathesis hooks for tests/app/api/test_schemathesis.py (loaded through SCHEMATHESIS_HOOKS).

Uploads are files in the tidy data contract; random bytes almost never are one, so stateful runs
would never get past POST /v1/datasets. This strategy makes CSVs that are often valid (trials of an
animal standing still or driving straight, consistent with the default world) and sometimes broken
in one cell, so the fuzzer reaches datasets, fits and their links as well as the validators.
"""

from __future__ import annotations

import schemathesis
from hypothesis import strategies as st

HEADER = "trial,t,x,y,heading,v,w,action_v,action_w,target_x,target_y"
GAIN_V, DT = 2.0, 0.1  # the shipped ensemble's world


@st.composite
def tidy_csv(draw) -> bytes:
    rows = [HEADER]
    for trial in range(1, draw(st.integers(1, 3)) + 1):
        steps = draw(st.integers(1, 6))
        action = draw(st.sampled_from([0.0, 0.25, 0.5, 1.0]))
        x = v = 0.0
        for k in range(steps):
            rows.append(f"{trial},{k * DT:.1f},{x!r},0,0,{v!r},0,{action},0,3.5,0")
            v = GAIN_V * action
            x = x + v * DT
    if draw(st.booleans()):  # break one cell
        r = draw(st.integers(1, len(rows) - 1))
        cells = rows[r].split(",")
        cells[draw(st.integers(0, len(cells) - 1))] = draw(st.sampled_from(["nan", "", "x", "1e309", "-2", "1e300"]))
        rows[r] = ",".join(cells)
    return ("\n".join(rows) + "\n").encode()


schemathesis.openapi.media_type("text/csv", tidy_csv())
