"""The equalities the benchmarks rely on, at small size, and the benchmark tools' clean-up.

* Facet labels of the abstraction builder (reach.facet, reach.predicted) equal the per-facet HiGHS LPs of
  tools/reach_highs.py (the ``reach_labelling`` baseline), and so do the LP optima ``t*`` themselves.
* tools/messaging_floor.py completes its ring and leaves no process behind, also when it fails.
* tools/process_tree.py samples a whole tree and stops what the command left running.

SSP values equal to stormpy on the ``ssp_stormpy`` benchmark's instances: test/test_ssp_stormpy.py.
Speed is measured by ``make bench``, never asserted here.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from blind_planner.abstraction.document import BOUNDARY, EXPLORABLE
from blind_planner.errors import OrchestratorError
from blind_planner.models.affine import predicted_model_set
from blind_planner.reach import facet as reach_facet
from blind_planner.reach import predicted as reach_predicted
from blind_planner.scenario.config import Scenario
from blind_planner.tools import reach_highs as rh
from blind_planner.tools.messaging_floor import N_RELAYS, measure_floor
from blind_planner.tools.process_tree import run_sampled

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def case_study_builder():
    """The case study with the observed tiles of the start-target segment identified (true linearisations)."""
    b = rh.route_identified_builder(Scenario.load(str(ROOT / "config" / "case_study.yaml")))
    return b, b.build(solve_blind=False)


def _some_tiles(builder, k_pred: int = 6) -> tuple[list[int], list[int]]:
    """Two identified tiles and ``k_pred`` predicted ones spread over the observed partition (seeded)."""
    p = builder.partition
    pred = [t for t in p.tile_ids() if not p.is_blind(t) and t not in builder.models]
    rng = np.random.default_rng(7)
    return sorted(builder.models)[:2], sorted(rng.choice(pred, size=k_pred, replace=False).tolist())


def test_identified_labels_and_robustness_equal_highs(case_study_builder):
    b, abstraction = case_study_builder
    ident, _ = _some_tiles(b)
    for t in ident:
        box, model = b.partition.box(t), b.models[t]
        labels, t_min = rh.identified_labels(box, model, b.input_box, exit_margin=b.exit_margin,
                                             side_margin=b.side_margin, L_df=b.L_df, L_g=b.L_g)
        fr = reach_facet.tile_facet_reachability(box, model, b.input_box, lipschitz=(b.L_df, b.L_g),
                                                 exit_margin=b.exit_margin, side_margin=b.side_margin)
        # the LP optimum is the vectorised stage-1 max-min robustness (same objective, same rows)
        np.testing.assert_allclose(t_min, np.min(fr.vertex_robustness[0], axis=-1), atol=1e-7, rtol=0)
        got = abstraction.tiles[t].facet_labels
        assert [g for g in got if g != BOUNDARY] == [lab for g, lab in zip(got, labels) if g != BOUNDARY]
        assert [lab == rh.CERTIFIED for lab in labels] == fr.feasible[0].tolist()


def test_predicted_labels_equal_highs(case_study_builder):
    b, abstraction = case_study_builder
    _, pred = _some_tiles(b)
    refs = [m for _, m in sorted(b.models.items())]
    seen, compared = set(), 0
    for t in pred:
        labels, t_min = rh.predicted_labels(b.partition.box(t), refs, b.input_box, exit_margin=b.exit_margin,
                                            side_margin=b.side_margin, L_df=b.L_df, L_g=b.L_g)
        for k, got in enumerate(abstraction.tiles[t].facet_labels):
            if got == BOUNDARY:
                continue
            assert got == labels[k], (t, k, t_min[k])
            seen.add(got)
            compared += 1
    assert compared >= 15 and {rh.CERTIFIED, rh.UNCERTAIN} <= seen   # not a vacuous comparison


def test_robust_lp_optimum_equals_vertex_enumeration_in_3d():
    """n = m = 3 (48 input cells): the per-facet LP's min over vertices of the best cell's t* is the batched
    enumeration's, for both senses, and the predicted labels agree on every facet of two tiles."""
    s = Scenario.from_dict(copy.deepcopy(rh.SCENARIO_3D))
    b = rh.route_identified_builder(s)
    p = b.partition
    refs = [m for _, m in sorted(b.models.items())]
    tiles = [t for t in p.tile_ids() if not p.is_blind(t) and t not in b.models][:2]
    lo = np.array([p.box(t).lo for t in tiles])
    hi = np.array([p.box(t).hi for t in tiles])
    batch = reach_facet.ModelBatch.from_models(refs)
    centres, eps = reach_predicted.predicted_model_sets(lo, hi, batch, b.L_df, b.L_g,
                                                        np.array([[i, 0] for i in range(len(tiles))]))
    expand = reach_facet.robust_facet_reachability(lo, hi, centres, eps, b.input_box, sense="expand",
                                                   exit_margin=0.0, side_margin=0.0, controls=False)
    cells = reach_facet.input_cells(b.input_box, "l2")
    for i, t in enumerate(tiles):
        theta = predicted_model_set(refs[0], p.box(t).center, b.L_df, b.L_g)
        for k in range(2 * p.n):
            lp = rh.facet_lp(p.box(t), theta.center, (theta.eps_A, theta.eps_B, theta.eps_c), cells, k,
                             kappa=-1.0, exit_margin=0.0, side_margin=0.0, remainder=0.0)
            assert lp.status == 0
            assert lp.t_min == pytest.approx(float(np.min(expand.vertex_robustness[i, k])), abs=1e-7)
    rem = reach_facet.tile_remainder(lo, hi, 0.5 * (lo + hi), b.input_box, b.L_df, b.L_g)
    ours = reach_predicted.predicted_reachability(lo, hi, batch, b.input_box, b.L_df, b.L_g, reference="intersection",
                                                  exit_margin=b.exit_margin, side_margin=b.side_margin, remainder=rem)
    names = {reach_predicted.CERTIFIED: rh.CERTIFIED, reach_predicted.UNCERTAIN: rh.UNCERTAIN,
             reach_predicted.EXCLUDED: rh.EXCLUDED}
    for i, t in enumerate(tiles):
        labels, _ = rh.predicted_labels(p.box(t), refs, b.input_box, exit_margin=b.exit_margin,
                                        side_margin=b.side_margin, L_df=b.L_df, L_g=b.L_g)
        assert labels == [names[int(v)] for v in ours.labels[i]]


def test_compare_labels_counts_a_mismatch(case_study_builder):
    b, abstraction = case_study_builder
    t = next(t for t, info in abstraction.tiles.items()
             if not info.blind and any(lab not in (BOUNDARY, rh.UNCERTAIN) for lab in info.facet_labels))
    labels = {t: list(abstraction.tiles[t].facet_labels)}
    k = next(k for k, lab in enumerate(labels[t]) if lab not in (BOUNDARY, rh.UNCERTAIN))
    t_min = {t: [0.5] * len(labels[t])}
    compared, mismatched, closest = rh.compare_labels(abstraction, labels, t_min)
    assert mismatched == 0 and compared == sum(lab != BOUNDARY for lab in labels[t]) and closest == 0.5
    labels[t][k] = rh.UNCERTAIN
    assert rh.compare_labels(abstraction, labels, t_min)[1] == 1


def test_compare_labels_reads_explorable_as_the_excluded_label_it_replaced(case_study_builder):
    b, abstraction = case_study_builder
    t = next(t for t, info in abstraction.tiles.items()
             if not info.blind and any(lab != BOUNDARY for lab in info.facet_labels))
    k = next(k for k, lab in enumerate(abstraction.tiles[t].facet_labels) if lab != BOUNDARY)
    tiles = dict(abstraction.tiles)
    relabelled = list(tiles[t].facet_labels)
    relabelled[k] = EXPLORABLE
    tiles[t] = dataclasses.replace(tiles[t], facet_labels=relabelled)
    ours = dataclasses.replace(abstraction, tiles=tiles)
    reference = [rh.EXCLUDED if lab == EXPLORABLE else lab for lab in relabelled]   # what HiGHS would say
    labels, t_min = {t: reference}, {t: [0.5] * len(relabelled)}
    assert rh.compare_labels(ours, labels, t_min)[1] == 0
    for other in (rh.CERTIFIED, rh.UNCERTAIN):
        labels[t][k] = other
        assert rh.compare_labels(ours, labels, t_min)[1] == 1


# ------------------------------------------------------------------------------------------ process tools
def _ours_alive(marker: str) -> list[int]:
    """Live processes whose command line mentions ``marker`` (a path only this test uses)."""
    out = []
    for entry in os.scandir("/proc"):
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                cmd = Path(entry.path, "cmdline").read_bytes().decode(errors="replace")
                state = Path(entry.path, "stat").read_text().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if marker in cmd and state != "Z":
                out.append(int(entry.name))
    return out


def test_messaging_floor_completes_and_cleans_up(tmp_path):
    data = measure_floor(steps=10, warmup=3, timeout_s=90.0, log_dir=tmp_path)
    rt = data["round_trip_s"]
    assert len(rt) == 10 and all(0.0 < x < 5.0 for x in rt)
    assert sorted(data["pids"]) == [f"relay{i}" for i in range(N_RELAYS)]
    assert all(code is not None for code in data["exit_codes"].values())
    for pid in data["pids"].values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert _ours_alive(str(tmp_path)) == []


def test_messaging_floor_failure_stops_every_relay(tmp_path):
    with pytest.raises(OrchestratorError, match="round trips"):
        measure_floor(steps=10**9, warmup=0, timeout_s=3.0, log_dir=tmp_path)
    assert _ours_alive(str(tmp_path)) == []
    assert len(list(tmp_path.glob("relay*.log"))) == N_RELAYS


def test_process_tree_samples_children_and_kills_leftovers(tmp_path):
    marker = str(tmp_path / "leftover")
    pidfile = tmp_path / "child.pid"
    script = ("import subprocess, sys, time\n"
              f"p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)', {marker!r}])\n"
              f"open({str(pidfile)!r}, 'w').write(str(p.pid))\n"
              "x = bytearray(64 << 20)\n"       # 64 MiB resident in the parent
              "time.sleep(1.0)\n")
    got = run_sampled([sys.executable, "-c", script], timeout_s=30.0, interval_s=0.05)
    assert got.returncode == 0 and not got.timed_out
    child = int(pidfile.read_text())
    assert child in got.processes and len(got.processes) >= 2
    assert got.hwm_sum_kib >= got.peak_rss_sum_kib >= 64 * 1024
    assert _ours_alive(marker) == []      # the orphaned grandchild was stopped by its pid


def test_process_tree_timeout_stops_the_command(tmp_path):
    marker = str(tmp_path / "sleeper")
    got = run_sampled([sys.executable, "-c", "import time; time.sleep(60)", marker], timeout_s=0.5)
    assert got.timed_out and got.returncode is not None and got.wall_s < 30.0
    assert _ours_alive(marker) == []


# ------------------------------------------------------------------------------------------ bench output
def _result(name: str, ratio: float, **row) -> dict:
    s = {"n": 1, "median": 1.0, "p10": 1.0, "p90": 1.0, "min": 1.0, "max": 1.0, "mean": 1.0}
    return {"title": name, "unit": "s", "rows": [{"case": "c", "unit": "ms", "ours": s, "baseline": s,
                                                  "ratio": ratio, **row}],
            "verdict": {"equal": True, "label": "Runs succeeded", "runs": 1}}


def test_only_keeps_previous_tables_with_their_date(tmp_path):
    from blind_planner.tools import bench

    env = {"machine": "m", "cpus": 2, "load_average": [1.0, 1.0, 1.0]}
    old = {"date": "2000-01-01 00:00 UTC", "repeats": 3, "environment": env,
           "benchmarks": {"blind_facet_nominal": _result("old table", 5.0)}}
    path = tmp_path / "results.json"
    path.write_text(json.dumps(old))
    new = {"date": "2000-02-02 00:00 UTC", "repeats": 1, "environment": env,
           "benchmarks": {"ros_memory": _result("new table", 2.5, ratio_kind="ours / floor")}}
    merged = bench.merged_with_previous(new, json_path=path)
    names = list(merged["benchmarks"])
    assert set(names) == {"blind_facet_nominal", "ros_memory"}
    assert names.index("blind_facet_nominal") < names.index("ros_memory")     # registration order
    assert merged["benchmarks"]["blind_facet_nominal"]["measured"]["date"] == old["date"]
    md = bench.render_markdown(merged)
    assert f"measured {old['date']}" in md and "2.5x (ours / floor)" in md
    assert "Runs succeeded: **yes** (runs = 1)" in md and "label" not in md
