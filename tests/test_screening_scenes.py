"""The bundled model's fused score and conflict head on constructed scenes: an approaching crossing
pair must score above a stopped queue and a parallel platoon, and the explanation must name the
crossing pair. (A behavioural check of the trained artefact, not of the arithmetic.)"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from model.features import Segment

BUNDLED = Path(__file__).resolve().parents[1] / "model" / "bundled" / "riskscreen-small.onnx"
H, DT = 10, 0.1


def _segment(sid: str, starts, velocities, extra_agents=()) -> Segment:
    """Cars driving straight at constant velocity for the 1 s history, ending at `starts`."""
    rows = list(zip(starts, velocities, strict=True)) + list(extra_agents)
    t = (np.arange(H) - (H - 1)) * DT
    x, y, vx, vy, psi = (np.zeros((len(rows), H)) for _ in range(5))
    for a, ((x0, y0), (ux, uy)) in enumerate(rows):
        x[a], y[a], vx[a], vy[a] = x0 + ux * t, y0 + uy * t, ux, uy
        psi[a] = math.atan2(uy, ux) if (ux or uy) else 0.0
    n = len(rows)
    return Segment(id=sid, dt=DT, agent_ids=[f"{sid}{a}" for a in range(n)], agent_types=["car"] * n,
                   length=np.full(n, 4.5), width=np.full(n, 1.8), x=x, y=y, vx=vx, vy=vy, heading=psi,
                   valid=np.ones((n, H), bool), polylines=[])


def scenes() -> dict[str, Segment]:
    # two cars 22 m from a crossing point at 10 m/s: they meet there in 2.2 s
    crossing = _segment("c", [(-22.0, 0.0), (0.0, -22.0)], [(10.0, 0.0), (0.0, 10.0)],
                        extra_agents=[((30.0, 30.0), (0.0, 0.0))])
    queue = _segment("q", [(-7.0 * k, 0.0) for k in range(4)], [(0.0, 0.0)] * 4)
    platoon = _segment("p", [(-25.0 * k, 0.0) for k in range(4)] + [(-25.0 * k + 10, 3.6) for k in range(3)],
                       [(10.0, 0.0)] * 7)
    return {"crossing": crossing, "queue": queue, "platoon": platoon}


@pytest.fixture(scope="module")
def results():
    from training.screen import OnnxScreener, ScreenConfig

    if not BUNDLED.is_file():
        pytest.skip(f"no bundled model at {BUNDLED}")
    scorer = OnnxScreener(BUNDLED, ScreenConfig())
    if not scorer.combiner.calibrated:
        pytest.fail("the bundled model has no fitted combiner (export it with --fit-split)")
    segs = scenes()
    return dict(zip(segs, scorer.results(list(segs.values()), top_k=3), strict=True))


def test_a_crossing_pair_scores_above_a_stopped_queue_and_a_platoon(results):
    cross = results["crossing"]
    for other in ("queue", "platoon"):
        assert cross["conflict_probability"] > results[other]["conflict_probability"], other  # fused
    assert cross["pred_conflict"] > 0.0 == results["queue"]["pred_conflict"]


@pytest.mark.xfail(strict=True, reason="known weakness of the bundled model: its conflict head alone rates "
                   "the map-less stopped queue (0.037) above the crossing pair (0.010); the fused score, "
                   "with the predicted-future SSMs, ranks them right (test above)")
def test_the_conflict_head_alone_ranks_the_crossing_first(results):
    cross = results["crossing"]
    for other in ("queue", "platoon"):
        assert cross["conflict_max"] > results[other]["conflict_max"], other


def test_the_explanation_names_the_crossing_pair(results):
    cross = results["crossing"]
    assert {cross["driver"], cross["counterpart"]} == {"c0", "c1"}
    assert 0.0 < cross["peak_t_s"] <= 3.0
