"""Results files (experiments.results): CSV and JSON round trips (lists, booleans, non-finite values), the
provenance block, and the figures written for each swept parameter."""

import math

from omega_jax.experiments import results
from omega_jax.experiments.metrics import CLEARANCE_BINS

ROWS = [{"clearance": c, "planner": p, "success_rate": 0.5 + c, "energy_mean": 50.0 + 10 * c, "ok": True,
         "status_counts": [3, 0, 1, 0, 0, 0], "clearance_histogram": list(range(len(CLEARANCE_BINS) - 1)),
         "clearance_q05": math.nan if c == 0.3 and p == "esdf" else 0.1}
        for p in ("agr", "esdf") for c in (0.2, 0.3)]


def test_csv_and_json_round_trip(tmp_path):
    results.write_csv(tmp_path / "r.csv", ROWS)
    back = results.read_csv(tmp_path / "r.csv")
    assert len(back) == len(ROWS)
    for a, b in zip(ROWS, back):
        for k, v in a.items():
            assert (math.isnan(b[k]) and math.isnan(v)) if isinstance(v, float) and math.isnan(v) else b[k] == v, k
    meta = results.provenance({"count": "4"})
    assert {"command", "commit", "cpu", "device", "jax", "args"} <= set(meta)
    results.write_json(tmp_path / "r.json", meta, ROWS)
    meta_back, rows_back = results.read_json(tmp_path / "r.json")
    assert meta_back["args"] == {"count": "4"}
    assert math.isnan(rows_back[3]["clearance_q05"]) and rows_back[0] == ROWS[0]


def test_figures_are_written(tmp_path):
    written = results.plot_results(tmp_path, ROWS, ["clearance"])
    assert sorted(p.name for p in written) == ["clearance.png", "sweep_clearance.png"]
    assert all(p.stat().st_size > 1000 for p in written)
    assert not list(tmp_path.glob(".*.tmp"))
