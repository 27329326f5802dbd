# Named station scenarios. Load one with station.scenario.load_scenario(name=...), or
# `python -m station --config_name NAME`. Every key not given keeps the default of station/scenario.py.

# The station demo: 8 seen objects poured onto the table.
demo:
  seed: 0
  objects: {split: seen, count: 8}
  clutter: {mode: cluttered}

# The paper's settings on held-out objects.
cluttered_novel:
  seed: 1
  objects: {split: novel, count: 8}
  clutter: {mode: cluttered}

arranged_novel:
  seed: 2
  objects: {split: novel, count: 8}
  clutter: {mode: arranged}

arranged_seen:
  seed: 3
  objects: {split: seen, count: 8}
  clutter: {mode: arranged}

# Nothing on the table (robot, camera, table and bin only).
empty:
  objects: {count: 0}

# A camera without noise, for ground-truth depth.
ideal_camera:
  objects: {split: seen, count: 8}
  camera: {noise: {enabled: false}}
