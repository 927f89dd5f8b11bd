"""The dashboard's entity paths and its rerun blueprint: one place names every panel.

Entities:
- `/map/<scene>/{free,obstacles,walls,goals}`, and traced agents under `/map/<scene>/agents/` (trace.py);
- `/view/<actor>/env<i>/{observation,goal}`: what a traced agent sees;
- `/curves/{length,reward,max_value}/<scene>/goal_<g>`, and `/curves/length/<scene>/goal_<g>/optimal`;
- `/learner/...`: losses, entropy, beta and KL, throughput, policy lag, drops;
- `/fleet/actors_alive`, `/fleet/frames_per_second/<actor>`, `/fleet/last_seen_seconds/<actor>`, and
  the join and leave log `/fleet/events`.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

CURVES = ("length", "reward", "max_value")
CURVE_TITLES = {
    "length": "Episode length (thin: optimal)",
    "reward": "Episode reward",
    "max_value": "Max value per episode",
}
FLEET_EVENTS = "/fleet/events"


def curve_entity(curve: str, scene: str, goal: int) -> str:
    return f"/curves/{curve}/{scene}/goal_{goal}"


def dashboard_blueprint(scenes: Sequence[str], views: Sequence[str] = (), bottleneck: bool = False) -> rrb.Blueprint:
    """Maps and first-person views on top; per-goal curves, learner curves and the fleet below.
    `views` are the `/view/...` entities of traced environments known so far."""
    maps = rrb.Tabs(*[rrb.Spatial2DView(origin=f"/map/{scene}", name=f"Map: {scene}") for scene in scenes], name="Maps")
    seen = [
        rrb.Horizontal(
            rrb.Spatial2DView(origin=f"{view}/observation", name=f"{view.removeprefix('/view/')} sees"),
            rrb.Spatial2DView(origin=f"{view}/goal", name="its goal"),
            name=view.removeprefix("/view/"),
        )
        for view in views
    ]
    top = rrb.Horizontal(maps, rrb.Tabs(*seen, name="Views"), column_shares=[3, 2]) if seen else maps
    curves = rrb.Tabs(
        *[
            rrb.Grid(
                *[
                    rrb.TimeSeriesView(
                        origin=f"/curves/{curve}/{scene}", name=f"{scene}: {CURVE_TITLES[curve].lower()}"
                    )
                    for scene in scenes
                ],
                name=CURVE_TITLES[curve],
            )
            for curve in CURVES
        ],
        name="Goals",
    )
    learner = [
        rrb.TimeSeriesView(origin="/learner/loss", name="Losses"),
        rrb.TimeSeriesView(origin="/learner/entropy", name="Entropy"),
        rrb.TimeSeriesView(origin="/learner/throughput", name="Frames/s, updates/s, bytes/s"),
        rrb.TimeSeriesView(origin="/learner/policy_lag", name="Policy lag"),
        rrb.TimeSeriesView(origin="/learner/dropped", name="Dropped and rejected"),
    ]
    if bottleneck:
        learner.append(rrb.TimeSeriesView(origin="/learner/vusfa", name="beta and KL"))
    fleet = rrb.Vertical(
        rrb.Horizontal(
            rrb.TimeSeriesView(origin="/fleet/frames_per_second", name="Actor frames/s"),
            rrb.TimeSeriesView(origin="/fleet/last_seen_seconds", name="Seconds since last seen"),
        ),
        rrb.Horizontal(
            rrb.TimeSeriesView(origin="/fleet/actors_alive", name="Actors alive"),
            rrb.TextLogView(origin=FLEET_EVENTS, name="Joins and leaves"),
        ),
        name="Fleet",
    )
    return rrb.Blueprint(
        rrb.Vertical(
            top,
            rrb.Tabs(curves, rrb.Grid(*learner, name="Learner"), fleet),
            row_shares=[1, 1],
        ),
        rrb.TimePanel(timeline="wall"),
        collapse_panels=True,
    )
