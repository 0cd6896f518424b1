"""benchmarks/registration.py's issue-7 verdicts and the with/without-graph comparison,
on rows made up here (the benchmark itself is run by hand: `--quick` for a smoke test)."""
from __future__ import annotations

import time

import pytest

from benchmark_scripts import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("registration")


def rows(bench, flight_graph_ate: float, hallway_graph_wall_s: float):
    """Made-up cells; the hallway's method 4 run took 80 s, its graph cell ``hallway_graph_wall_s``."""
    g = bench.GRAPH
    graph = lambda graph_s, wall_s=100.0: {"graph_s": graph_s, "remap_s": 5.0, "wall_s": wall_s,  # noqa: E731
                                           "share": graph_s / wall_s, "accepted": 2, "candidates": 3}
    return [
        {"recording": "workspace", "method": "method 4", "yaw": 0.4, "fps": 20.0},
        {"recording": "workspace", "method": g, "yaw": 0.2, "fps": 15.0, "graph": graph(10.0)},
        {"recording": "hallway", "method": "method 4", "drift": 0.6, "fps": 20.0, "run_s": 80.0},
        {"recording": "hallway", "method": g, "drift": 0.4, "frames": 900, "fps": 15.0,
         "graph": graph(20.0, hallway_graph_wall_s)},
        {"recording": "flight", "method": "method 4", "ate": 0.020, "fps": 20.0},
        {"recording": "flight", "method": g, "ate": flight_graph_ate, "fps": 15.0, "graph": graph(10.0)},
        {"recording": "tum fr1_xyz", "method": g, "ate": 0.020, "fps": 10.0, "graph": graph(5.0)},
        {"recording": "door-loop", "method": g, "end_m": 0.03, "fps": 15.0, "graph": graph(10.0)},
    ]


RECS = [{"name": n} for n in ("workspace", "hallway", "flight", "tum fr1_xyz", "door-loop")]


def test_issue_7_targets_are_judged_from_the_graph_cells(bench):
    lines = bench.graph_targets(rows(bench, 0.0130, 100.0), RECS)
    verdict = {ln.split(":")[0]: ln.rsplit("-> ", 1)[1] for ln in lines}
    assert verdict == {"[7] workspace method 4 + graph yaw error after the full turn < 0.3°": "met",
                       "[7] hallway method 4 + graph end-point drift < 0.3 % of the path": "NOT met",
                       "[7] hallway (900 frames)": "met",          # 100 s against method 4's 80 s: 25 %
                       "[7] flight method 4 + graph ATE ≥ 30 % below method 4": "met",   # 35 % below
                       "[7] tum fr1_xyz": "NOT met",
                       "[7] door-loop method 4 + graph": "met"}
    assert any("(80.0 s, same run): 25 %" in ln for ln in lines) and any("(35 % below)" in ln for ln in lines)
    worse = bench.graph_targets(rows(bench, 0.0150, 105.0), RECS)   # 25 % below; 105 s on 80 s: 31 %
    assert sum(ln.endswith("NOT met") for ln in worse) == 4
    unclosed = rows(bench, 0.0130, 100.0)
    unclosed[-1]["graph"]["accepted"] = 0      # 3 cm at the end, but no loop closed: not the target
    door = bench.graph_targets(unclosed, RECS)[-1]
    assert "(0 closures accepted)" in door and door.endswith("NOT met")


def test_comparison_has_a_line_per_recording_with_both_cells(bench):
    lines = bench.graph_comparison(rows(bench, 0.0130, 100.0))
    assert [ln.split()[0] for ln in lines] == ["workspace", "hallway", "flight"]   # tum, door-loop: no method 4 row
    assert "ATE 0.0200 → 0.0130 m" in lines[2] and "frames/s 20.0 → 15.0" in lines[2]
    assert "loops 2/3" in lines[2] and "20 % of the run" in lines[1]


def test_tum_verdict_is_the_default_runs_and_the_seed_spread_is_printed_beside_it(bench):
    base = [{"recording": "tum fr1_xyz", "method": "KISS-ICP", "ate": 0.036, "fps": 5.0},
            {"recording": "tum fr1_xyz", "method": "open3d f2f", "ate": 0.035, "fps": 30.0}]
    cells = [{"recording": "tum fr1_xyz", "method": "method 4", "ate": 0.0249, "fps": 30.0},
             {"recording": "tum fr1_xyz", "method": "method 4, seed 1000", "ate": 0.0262, "fps": 30.0},
             {"recording": "tum fr1_xyz", "method": "method 4, seed 2000", "ate": 0.0230, "fps": 30.0},
             {"recording": "tum fr1_xyz", "method": "method 3", "ate": 0.0260, "fps": 30.0}]
    lines = [ln for ln in bench.targets(base + cells, [{"name": "tum fr1_xyz"}]) if "below every baseline" in ln]
    m4, m3 = lines
    assert "ATE 2.49 cm" in m4 and "-> met;" in m4
    assert m4.endswith("seeds 0, 1000, 2000: mean 2.47 cm, 2.30–2.62")
    assert m3.endswith("-> NOT met")  # no seed cells: no spread
    labels = [c for c, _ in bench._cells(False, tum=True)]
    assert [c for c in labels if "seed" in c] == ["method 3, seed 1000", "method 3, seed 2000",
                                                   "method 4, seed 1000", "method 4, seed 2000"]
    assert not [c for c in [c for c, _ in bench._cells(True)] if "seed" in c]  # the simulations: the default only


def test_host_steal_is_the_share_of_cpu_time_between_two_proc_stat_lines(bench):
    before = "cpu  1000 0 100 5000 10 0 5 200 0 0\n"
    after = "cpu  1550 0 150 5300 10 0 5 300 0 0\n"      # 1,000 ticks passed, 100 of them stolen
    assert bench.steal_percent(before, after) == pytest.approx(10.0)
    assert bench.steal_percent(None, after) is None and bench.steal_percent(before, before) is None
    line = bench.host_cpu_line()
    if line is not None:                                   # Linux: the real line parses
        time.sleep(0.05)
        share = bench.steal_percent(line, bench.host_cpu_line())
        assert line.startswith("cpu ") and (share is None or 0.0 <= share <= 100.0)


def test_frames_per_second_verdict_names_the_slow_cells_and_the_hosts_steal(bench):
    cells = [{"recording": "hallway", "method": "method 3", "size": "224×171", "fps": 18.7, "steal": 21.0},
             {"recording": "hallway", "method": "method 4", "size": "224×171", "fps": 26.0, "steal": 2.0},
             {"recording": "workspace", "method": "method 2", "size": "224×171", "fps": 25.0}]
    line = next(ln for ln in bench.targets(cells, [{"name": "hallway"}, {"name": "workspace"}]) if "≥ 20" in ln)
    assert "(methods 1-4, 3 cells): min 18.7 -> NOT met" in line
    assert "below: hallway method 3 18.7 (steal 21 %)" in line
    assert line.endswith("the host took 21 % of the CPU time at most in these cells (steal)")
    table = bench.format_table(cells, markdown=True).splitlines()
    assert "| host steal % |" in table[0] and "| 18.7 | 21 |" in table[2] and "| 25.0 | – |" in table[4]


def issue_24_rows(bench) -> list[dict]:
    """Made-up cells for issue 24's verdicts (ATE in m, drift in %)."""
    cell = lambda rec, method, ate, **kw: {"recording": rec, "method": method, "ate": ate, "fps": 20.0, **kw}  # noqa: E731
    g = bench.GRAPH
    return [
        cell("hallway", "method 1", 0.050), cell("hallway", "method 3", 0.040),
        cell("hallway", "method 4", 0.020), cell("hallway", g, 0.019),
        cell("flight", "method 1", 0.030), cell("flight", "method 3", 0.025),
        cell("flight", "method 4", 0.020), cell("flight", g, 0.025),            # 80 % of method 3; the graph worse
        cell("hybrid s1", "method 1", 0.060), cell("hybrid s1", "method 3", 0.050),
        cell("hybrid s1", "method 4", 0.020, drift=0.6), cell("hybrid s1", g, 0.020),
        cell("hybrid s2", "method 1", 0.040), cell("hybrid s2", "method 3", 0.050),
        cell("hybrid s2", "method 4", 0.045, drift=1.2),                          # above method 1
        cell("demo", "method 1", 0.020), cell("demo", "method 3", 0.015), cell("demo", "method 4", 0.012),
        # TUM: method 4 0.5 mm above method 3, the seeds spread method 3 over 2.2 mm: a tie
        cell("tum fr1_xyz", "method 3", 0.0250), cell("tum fr1_xyz", "method 4", 0.0255),
        cell("tum fr1_xyz", "method 3, seed 1000", 0.0240), cell("tum fr1_xyz", "method 3, seed 2000", 0.0262),
        cell("tum fr1_xyz", "method 4, seed 1000", 0.0249), cell("tum fr1_xyz", "method 4, seed 2000", 0.0258),
        # 1.5 mm above, the seeds spread 0.3 mm: no tie; 7.5 % above method 3
        cell("tum fr1_xyz 224", "method 3", 0.0200), cell("tum fr1_xyz 224", "method 4", 0.0215),
        cell("tum fr1_xyz 224", "method 3, seed 1000", 0.0202), cell("tum fr1_xyz 224", "method 3, seed 2000", 0.0199),
        cell("tum fr1_xyz 224", "method 4, seed 1000", 0.0214), cell("tum fr1_xyz 224", "method 4, seed 2000", 0.0216),
        cell("door-loop", "method 4", 0.030), cell("door-loop", g, 0.010),
        cell("memory 60", "method 4", None),
    ]


RECS_24 = [{"name": n} for n in ("hallway", "flight", "hybrid s1", "hybrid s2", "demo", "tum fr1_xyz",
                                 "tum fr1_xyz 224", "door-loop")] + [{"name": "memory 60", "evaluate": False}]


def test_issue_24_targets_are_judged_from_the_same_runs_cells(bench):
    lines = bench.issue24_targets(issue_24_rows(bench), RECS_24)
    verdict = {ln.split(":")[0]: ln.rsplit("-> ", 1)[1] for ln in lines}
    best = "method 4 ATE ≤ min(method 1, method 3)"
    share = "method 4 ATE ≤ 0.7 × min(method 1, method 3)"
    assert verdict == {
        f"[24] hallway {best}": "met", f"[24] flight {best}": "met", f"[24] hybrid s1 {best}": "met",
        f"[24] hybrid s2 {best}": "NOT met", f"[24] demo {best}": "met",
        "[24] tum fr1_xyz method 4 ATE ≤ method 3": "met",               # a tie within the seed spread
        "[24] tum fr1_xyz 224 method 4 ATE ≤ method 3": "NOT met",
        f"[24] hallway {share}": "met", f"[24] flight {share}": "NOT met",
        f"[24] hybrid s1 {share}": "met", f"[24] hybrid s2 {share}": "NOT met",
        "[24] hybrid s1 method 4 ATE < 3 cm and end-point drift < 1 % of the path": "met",
        "[24] hybrid s2 method 4 ATE < 3 cm and end-point drift < 1 % of the path": "NOT met",
        "[24] demo method 4 ATE < 2 cm": "met",
        "[24] tum fr1_xyz method 4 ATE within 3 % of method 3 or better": "met",
        "[24] tum fr1_xyz 224 method 4 ATE within 3 % of method 3 or better": "NOT met",
        f"[24] hallway {bench.GRAPH} ATE ≤ method 4": "met", f"[24] flight {bench.GRAPH} ATE ≤ method 4": "NOT met",
        f"[24] hybrid s1 {bench.GRAPH} ATE ≤ method 4": "met",           # equal counts
        f"[24] door-loop {bench.GRAPH} ATE ≤ method 4": "met",
    }   # door-loop has no method 1 or 3, hybrid s2 and the demo no graph cell, the memory rows are not evaluated
    text = "\n".join(lines)
    assert "[24] hybrid s2 method 4 ATE ≤ min(method 1, method 3): 4.50 cm vs method 1 4.00 cm, method 3 5.00 cm" in text
    assert "tum fr1_xyz method 4 ATE ≤ method 3: 2.55 cm vs method 3 2.50 cm; 0.05 cm above, the seed spread " \
           "(seeds 0, 1000, 2000) 0.22 cm: a tie -> met" in text
    assert "0.15 cm above, the seed spread (seeds 0, 1000, 2000) 0.03 cm: beyond it -> NOT met" in text
    assert "flight method 4 ATE ≤ 0.7 × min(method 1, method 3): 2.00 vs 0.7 × 2.50 cm (80 % of it)" in text
    assert "hybrid s2 method 4 ATE < 3 cm and end-point drift < 1 % of the path: ATE 4.50 cm, drift 1.20 %" in text
    assert "tum fr1_xyz 224 method 4 ATE within 3 % of method 3 or better: 2.15 vs 2.00 cm (+7.5 %)" in text


def test_issue_24_verdicts_without_a_result_are_not_judged_and_tum_without_seeds_has_no_tie(bench):
    rows = [{"recording": "hybrid s1", "method": "method 1", "ate": None, "note": "failed: x"},
            {"recording": "hybrid s1", "method": "method 3", "ate": 0.05},
            {"recording": "hybrid s1", "method": "method 4", "ate": 0.02, "drift": None},
            {"recording": "tum fr1_xyz", "method": "method 3", "ate": 0.0250},
            {"recording": "tum fr1_xyz", "method": "method 4", "ate": 0.0251}]
    lines = bench.issue24_targets(rows, [{"name": "hybrid s1"}, {"name": "tum fr1_xyz"}])
    verdict = {ln.split(":")[0]: ln.rsplit("-> ", 1)[1] for ln in lines}
    assert verdict["[24] hybrid s1 method 4 ATE ≤ min(method 1, method 3)"] == "n/a"
    assert verdict["[24] hybrid s1 method 4 ATE ≤ 0.7 × min(method 1, method 3)"] == "n/a"
    assert verdict["[24] hybrid s1 method 4 ATE < 3 cm and end-point drift < 1 % of the path"] == "n/a"
    assert verdict["[24] tum fr1_xyz method 4 ATE ≤ method 3"] == "NOT met"     # no seed cells: no spread
    assert verdict["[24] tum fr1_xyz method 4 ATE within 3 % of method 3 or better"] == "met"


def test_default_set_rows_and_only(bench, tmp_path):
    import argparse

    args = argparse.Namespace(recs=[], quick=True, tum=str(tmp_path / "no_tum"), only=["demo"],
                              hybrid_source=str(tmp_path / "no.mat"))
    log = []
    recs = bench.build_set(args, tmp_path, log=log.append)
    assert [r["name"] for r in recs] == ["demo"] and recs[0]["path"] == bench.DEMO
    assert [c for c, _ in recs[0]["cells"]][:5] == ["method 1", "method 2", "method 3", "method 4", bench.GRAPH]
    args.only = ["hybrid"]
    assert bench.build_set(args, tmp_path, log=log.append) == []
    assert log[-1].startswith("skipped the hybrid flight:")
    assert bench._selected(["tum"], "tum fr1_xyz 224") and bench._selected(None, "hybrid s2")
    assert not bench._selected(["hybrid s1"], "hybrid s2") and not bench._selected(["tum"], "tumble")
    assert list(bench.HYBRID_SEEDS) == ["hybrid s1", "hybrid s2"]
