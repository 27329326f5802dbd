"""A small rendered clutter scene shared by the detector tests (station camera with its noise model)."""

from functools import lru_cache

from flexlog.geometry import Intrinsics
from station.clutter import scene_for
from station.render import render_scene
from station.scenario import load_scenario


@lru_cache(maxsize=1)
def rendered_view():
    scenario = load_scenario("demo", text="seed: 5\nobjects: {count: 5}")
    view = render_scene(scenario, scene_for(scenario))[0]
    return scenario, view, Intrinsics.from_matrix(view.K, view.depth.shape[1], view.depth.shape[0])
