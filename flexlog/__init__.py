"""FlexLoG 6-DoF grasp detection (guidance, regions, Local Grasp model, decoding, metric, Drake block).

The detector is not built yet; see the project's issues. This package never imports `station` or `planning`.
"""
