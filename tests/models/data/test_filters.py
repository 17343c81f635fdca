"""Trial filters and exclusions (models/data/filters.py): each trial counted once, under the first
test it fails, in FILTER_ORDER; a filter needs its column; everything filtered out is refused."""

from __future__ import annotations

import pytest

from models.agent.bundle import load_bundle
from tests.helpers.trials import concat, labelled, raises, synthetic_trial, to_csv, two_sessions
from tests.helpers.trials import prepare_csv as ingest


@pytest.fixture(scope="module")
def spec():
    return load_bundle("default").spec


@pytest.fixture(scope="module")
def sessions():
    return two_sessions()


ALL_FILTERS = {
    "duration_s": [0.5, 2.0],
    "min_target_distance": 1.0,
    "rewarded_only": True,
    "conditions": ["light"],
    "last_fraction_of_session": 0.5,
}


def test_filters_count_what_each_removed_in_their_order(spec, sessions):
    prepared, _ = ingest(spec, to_csv(sessions), filters=ALL_FILTERS)
    s = prepared.summary
    # s1 (1-6): last half = 4, 5, 6; s2 (7-10): last half = 9, 10. Each trial is counted once, under
    # the first test it fails: 7 too short; 1 (0.7 s) fine on duration, 2 too long for it; 3 near
    # its target; 4, 9 unrewarded; 1, 5 dark; 8 before the last half of s2.
    assert s["excluded"] == {
        "too_short": 1,
        "too_long": 0,
        "duration": 1,
        "min_target_distance": 1,
        "rewarded_only": 2,
        "conditions": 2,
        "last_fraction_of_session": 1,
    }
    assert prepared.trials.ids == [6, 10] and s["n_trials"] == 2 and s["n_trials_uploaded"] == 10
    assert sum(s["excluded"].values()) == s["n_trials_uploaded"] - s["n_trials"]
    assert s["filters"] == ALL_FILTERS
    # Alone, the last-fraction filter keeps ⌈f·n⌉ of each session's trials, in time order then id.
    alone, _ = ingest(spec, to_csv(sessions), filters={"last_fraction_of_session": 0.5})
    assert alone.trials.ids == [4, 5, 6, 9, 10] and alone.summary["excluded"]["last_fraction_of_session"] == 4


def test_a_filter_needs_its_column(spec):
    lab = synthetic_trial(1, 12)
    with raises("missing-column", column="rewarded", field="filters.rewarded_only"):
        ingest(spec, to_csv(lab), filters={"rewarded_only": True})
    with raises("missing-column", column="condition", field="filters.conditions"):
        ingest(spec, to_csv(lab), filters={"conditions": ["dark"]})


def test_everything_filtered_out_is_an_error_naming_the_filters(spec, sessions):
    with raises("empty") as info:
        ingest(spec, to_csv(sessions), filters={"conditions": ["none"]})
    assert "conditions: 9" in str(info.value) and "loosen the filters" in str(info.value)


def test_a_trial_id_reused_by_another_subject_is_refused(spec):
    a = labelled(1, 10, session="s1", condition="c", rewarded=True, subject="m1")
    b = labelled(1, 10, session="s1", condition="c", rewarded=True, subject="m2")
    with raises("trial-id-reused", row=12, column="subject") as info:
        ingest(spec, to_csv(concat(a, b)))
    assert "unique" in str(info.value)
