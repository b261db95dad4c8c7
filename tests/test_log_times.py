"""Absolute times in the JSON topics are {sec, nsec} objects; recordings from before (integer ns) read the
same: analyze and export give equal figures and tables for both forms of one session."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from armbridge import topics
from armbridge.offline.analysis import analyze, load_for_analysis
from armbridge.offline.export import session_tables
from armbridge.offline.recording import load_session
from session_factory import SessionSpec, write_session

SPEC = SessionSpec(idle=100, seg=(300, 200, 200, 200, 200), fault_ticks=200, late_ticks=(150,),
                   limited={"joint_velocity": (200, 260)})


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    d = tmp_path_factory.mktemp("times")
    new, old = d / "s.mcap", d / "old" / "s.mcap"
    old.parent.mkdir()
    write_session(new, SPEC)
    write_session(old, dataclasses.replace(SPEC, legacy_times=True))
    return new, old


def test_the_two_forms_differ_on_disk(both):
    new, old = both
    js_new = load_session(new, topics=["/bridge/timing"]).topics["/bridge/timing"]
    js_old = load_session(old, topics=["/bridge/timing"]).topics["/bridge/timing"]
    assert "t_rx.sec" in js_new and "rx_ns" not in js_new
    assert "rx_ns" in js_old and "t_rx.sec" not in js_old
    assert js_old["rx_ns"].max() > 2**53  # what a JavaScript reader would round


def test_analyze_gives_the_same_figures_for_both(both):
    new, old = both
    a, b = (analyze(load_for_analysis(p)) for p in both)
    a.pop("files"), b.pop("files")
    assert json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)
    assert a["wrist"]["speed_mps"]["max"] > 0  # device time was used (the wrist speed needs it)


def test_export_gives_the_same_tables_for_both(both):
    new, old = both
    ta, tb = (session_tables(load_session(p), "s") for p in both)
    assert set(ta) == set(tb)
    for topic in ta:  # json: NaN (a null float) equals NaN; Table.equals would say no
        assert ta[topic].schema == tb[topic].schema, topic
        assert json.dumps(ta[topic].to_pylist(), default=repr) == json.dumps(tb[topic].to_pylist(), default=repr)
    timing = ta["/bridge/timing"].to_pydict()
    assert timing["latency_ns"] == [t - r for r, t in zip(timing["rx_ns"], timing["tx_ns"])]
    assert "t_rx_sec" not in timing


def test_time_ns_reads_both_forms_and_refuses_garbage():
    t = 1_765_650_123_456_789_012
    assert topics.time_ns(topics.seconds_nanos(t)) == t == topics.time_ns(t)
    assert topics.message_time_ns(topics.BRIDGE_TIMING, {"rx_ns": t}, "t_rx") == t
    assert topics.message_time_ns(topics.BRIDGE_TIMING, {"t_rx": {"sec": 1, "nsec": 2}}, "t_rx") == 1_000_000_002
    for bad in (None, "1", 1.5, {"sec": 1}, {"sec": "1", "nsec": 0}, True):
        assert topics.time_ns(bad) is None


def test_ns_columns_with_a_null_time():
    cols = {"log_time_ns": np.array([1, 2]), "t_rx.sec": np.array([5.0, np.nan]), "t_rx.nsec": np.array([7.0, np.nan])}
    out = topics.ns_columns(topics.BRIDGE_TIMING, cols)
    assert out["rx_ns"][0] == 5_000_000_007 and np.isnan(out["rx_ns"][1])
    assert "t_rx.sec" not in out
