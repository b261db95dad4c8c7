"""The offline tools: what a researcher runs on recordings after a session, never on the control path.

    recording.py    the session reader: an MCAP session -> numpy columns (damage-tolerant, armbridge.recorder.scan)
    analysis.py     `armbridge analyze`: per-session figures, plots and a report
    loop_timing.py  the loop from the controller's side: lag in periods from the raw frames, the UART floor
    replay.py       `armbridge replay`: the synergy level re-run over a recording, bit-exact, and what-ifs
    export.py       `armbridge export`: one Parquet table per topic
    view.py         `armbridge view`: a Rerun recording of a session
"""
