"""CPU inference for FlexLoG's networks: ONNX Runtime (the default) or torch eager (the training path, and the
fallback when onnxruntime is missing or `FLEXLOG_RUNTIME=torch`).

    runner = log_runner(model)           # OnnxLoG, or the model itself under the torch runtime
    output = runner(points_L)            # LoGOutput of torch tensors, as model(points_L)
    heatmap = heatmap_runner(net)(depth, intrinsics)   # (H, W) in [0, 1], as heatmap_net.predict_heatmap

The Local Grasp model runs in segments. The PointMLP encoder's dense layers (the embedding, each stage's layers
before and after its grouping, the pooling and the grasp heads) are ONNX graphs; between them the k nearest
neighbours and the neighbour max-pool run in the compiled kernels (`flexlog.compiled`), which ONNX Runtime's Gather
and ReduceMax do several times slower. The neighbours depend on the coordinates only, so they are found once, before
the first graph. The PointNet encoder, without grouping, is one graph. The heatmap network is one graph with a
dynamic image size.

Graphs are exported from the torch modules (`torch.onnx.export`) and kept by a digest of the
weights, the config and this module's layout: in memory, and for weights loaded from a file in
`$STATION_CACHE_DIR/onnx`, else `~/.cache/flexlog-station/onnx` (in memory only where that cannot be written).
Weights changed in place after the first detection are not seen: build a new detector. Outputs equal torch's to
float32 rounding (tests/test_runtime.py).
"""

import hashlib
import io
import json
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flexlog.model import COORD_SCALE, LocalGraspModel, LoGOutput, PointMLPEncoder, group_pool

RUNTIMES = ("onnx", "torch")
LAYOUT_VERSION = 1  # bump when the segments change: the cache key holds it
OPSET = 17

try:
    import onnxruntime as ort

    ort.set_default_logger_severity(3)
    ONNX_AVAILABLE = True
except ImportError:  # pragma: no cover - exercised where onnxruntime is not installed
    ONNX_AVAILABLE = False


class RuntimeChoiceError(ValueError):
    """A runtime that is unknown or cannot run here."""


def default_runtime() -> str:
    """`FLEXLOG_RUNTIME` when set (onnx or torch), else onnx where onnxruntime imports, else torch."""
    name = os.environ.get("FLEXLOG_RUNTIME", "").strip().lower()
    if name:
        return check_runtime(name)
    return "onnx" if ONNX_AVAILABLE else "torch"


def check_runtime(name: str) -> str:
    if name not in RUNTIMES:
        raise RuntimeChoiceError(f"runtime must be one of {list(RUNTIMES)}, got {name!r}")
    if name == "onnx" and not ONNX_AVAILABLE:
        raise RuntimeChoiceError("runtime 'onnx' needs the onnxruntime package (pip install onnxruntime); "
                            "use runtime 'torch' without it")
    return name


_BLAS = None


def single_threaded_blas():
    """A context in which numpy's and scipy's BLAS run on one thread (threadpoolctl). A detection's matrix
    products are small, and a BLAS pool's threads spin on after each one, taking the cores from the compiled
    kernels and ONNX Runtime that run next (docs/benchmarks.md, "Detection speed")."""
    global _BLAS
    from threadpoolctl import ThreadpoolController

    if _BLAS is None:  # found once: the libraries numpy and scipy have loaded by the first detection
        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")


def available_cores() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def cache_dir() -> Path:
    """``$STATION_CACHE_DIR/onnx`` if that variable is set, else ``~/.cache/flexlog-station/onnx``."""
    root = os.environ.get("STATION_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "flexlog-station") / "onnx"


def weights_digest(module: nn.Module, what: str, config) -> str:
    """A digest of a module's weights and buffers, its config and the export layout: the cache key."""
    h = hashlib.sha256()
    h.update(json.dumps({"what": what, "layout": LAYOUT_VERSION, "opset": OPSET, "torch": torch.__version__,
                         "config": str(config)}, sort_keys=True).encode())
    for name, tensor in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(np.ascontiguousarray(tensor.detach().cpu().numpy()).tobytes())
    return h.hexdigest()[:20]


def session(graph: bytes, threads: int) -> "ort.InferenceSession":
    """An ONNX Runtime session on the CPU with `threads` intra-op threads that do not spin between runs (the
    compiled kernels run in the gaps and need the cores)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.log_severity_level = 3
    return ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])


def _export(module: nn.Module, inputs: tuple, input_names: list[str], output_names: list[str],
            dynamic_axes: dict) -> bytes:
    buffer = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the exporter's notes on tracing and its own deprecation
        torch.onnx.export(module.eval(), inputs, buffer, dynamo=False, input_names=input_names,
                          output_names=output_names, dynamic_axes=dynamic_axes, opset_version=OPSET)
    return buffer.getvalue()


_MEMORY: dict[str, bytes] = {}


def _cached(key: str, export, persist: bool) -> bytes:
    """The graph of `key` from this process's exports or the cache folder, else `export()`; kept in memory and,
    with `persist`, written atomically to the cache folder where it can be written."""
    path = cache_dir() / f"{key}.onnx"
    graph = _MEMORY.get(key)
    if graph is None:
        graph = path.read_bytes() if path.is_file() else export()
        _MEMORY[key] = graph
    if persist and not path.is_file():
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".part", delete=False) as f:
                f.write(graph)
            os.replace(f.name, path)
        except OSError:  # a read-only home: the graph stays in memory
            pass
    return graph


# ----------------------------------------------------------------------------------------------------------------
# The Local Grasp model's segments


class _First(nn.Module):
    """points (K, N, 3) -> the first stage's (f, g, g_centre, rest) (`_GroupStage.prepare`)."""

    def __init__(self, encoder: PointMLPEncoder):
        super().__init__()
        self.encoder = encoder

    def forward(self, points):
        xyz = points * COORD_SCALE
        return self.encoder.stages[0].prepare(self.encoder.embed(xyz), xyz, self.encoder.stage_points[0])


class _Between(nn.Module):
    """Stage s - 1's pooled values -> stage s's (f, g, g_centre, rest)."""

    def __init__(self, encoder: PointMLPEncoder, s: int):
        super().__init__()
        self.encoder, self.s = encoder, s

    def forward(self, points, g_max, g_centre, sigma, rest):
        stages, m = self.encoder.stages, self.encoder.stage_points
        y = stages[self.s - 1].finish(g_max, g_centre, sigma, rest)
        xyz = points[:, :m[self.s - 1]] * COORD_SCALE
        return stages[self.s].prepare(y, xyz, m[self.s])


class _Last(nn.Module):
    """The last stage's pooled values -> the grasp heads' outputs."""

    def __init__(self, model: LocalGraspModel):
        super().__init__()
        self.model = model

    def forward(self, g_max, g_centre, sigma, rest):
        encoder = self.model.encoder
        y = encoder.stages[-1].finish(g_max, g_centre, sigma, rest)
        return tuple(self.model.heads(encoder.pool(y)))


class _Whole(nn.Module):
    def __init__(self, model: LocalGraspModel):
        super().__init__()
        self.model = model

    def forward(self, points):
        return tuple(self.model(points))


PREPARED = ["f", "g", "g_centre", "rest"]
POOLED = ["g_max", "g_centre_in", "sigma", "rest_in"]  # input names differ from outputs'


def export_log(model: LocalGraspModel, regions: int = 4) -> list[bytes]:
    """The Local Grasp model's ONNX graphs (see the module docstring), batch axis dynamic."""
    model = model.eval()
    config = model.config
    points = torch.from_numpy(np.random.default_rng(0).uniform(-0.05, 0.05, (regions, config.n_points, 3))
                              .astype(np.float32))
    outputs = list(LoGOutput._fields)
    if not isinstance(model.encoder, PointMLPEncoder):
        return [_export(_Whole(model), (points,), ["points"], outputs, {"points": {0: "K"}, **_batch(outputs)})]
    encoder = model.encoder
    with torch.no_grad():
        neighbours = [torch.tensor(n.numpy()) for n in encoder.neighbours(points)]
        graphs = [_export(_First(encoder), (points,), ["points"], PREPARED, {"points": {0: "K"}, **_batch(PREPARED)})]
        prepared = _First(encoder)(points)
        for s in range(1, len(encoder.stages)):
            pooled = _pooled(prepared, neighbours[s - 1])
            graphs.append(_export(_Between(encoder, s), (points, *pooled), ["points", *POOLED], PREPARED,
                                  {"points": {0: "K"}, **_batch(POOLED), **_batch(PREPARED)}))
            prepared = _Between(encoder, s)(points, *pooled)
        pooled = _pooled(prepared, neighbours[-1])
        graphs.append(_export(_Last(model), pooled, POOLED, outputs, {**_batch(POOLED), **_batch(outputs)}))
    return graphs


def _batch(names: list[str]) -> dict:
    return {n: {0: "K"} for n in names}


def _pooled(prepared, neighbours):
    f, g, g_centre, rest = prepared
    g_max, sigma = group_pool(f, g, neighbours)
    return g_max, g_centre, sigma, rest


class OnnxLoG:
    """The Local Grasp model in ONNX Runtime: `runner(points_L)` gives `model(points_L)`'s LoGOutput (torch
    tensors). Inference only (no theta_bin teacher forcing)."""

    def __init__(self, model: LocalGraspModel, threads: int | None = None, persist: bool = False):
        check_runtime("onnx")
        self.model = model.eval()
        self.config = model.config
        self.threads = int(threads or available_cores())
        key = weights_digest(model, "log", model.config)
        count = len(model.config.stage_points) + 1 if isinstance(model.encoder, PointMLPEncoder) else 1
        exported: list[bytes] = []

        def export(i: int) -> bytes:  # all graphs at once, on the first miss
            if not exported:
                exported.extend(export_log(model))
            return exported[i]

        self.sessions = [session(_cached(f"log-{key}-{i}", lambda i=i: export(i), persist), self.threads)
                         for i in range(count)]

    def __call__(self, points_L: torch.Tensor) -> LoGOutput:
        self.model._check_points(points_L)
        points = np.ascontiguousarray(points_L.detach().cpu().numpy(), dtype=np.float32)
        if len(self.sessions) == 1:
            return LoGOutput(*(torch.from_numpy(o) for o in self.sessions[0].run(None, {"points": points})))
        with torch.inference_mode():
            neighbours = self.model.encoder.neighbours(torch.from_numpy(points))
        prepared = self.sessions[0].run(None, {"points": points})
        for s, sess in enumerate(self.sessions[1:-1], start=1):
            pooled = self._pool(prepared, neighbours[s - 1])
            prepared = sess.run(None, {"points": points, **dict(zip(POOLED, pooled, strict=True))})
        pooled = self._pool(prepared, neighbours[-1])
        out = self.sessions[-1].run(None, dict(zip(POOLED, pooled, strict=True)))
        return LoGOutput(*(torch.from_numpy(o) for o in out))

    @staticmethod
    def _pool(prepared, neighbours) -> list[np.ndarray]:
        f, g, g_centre, rest = (torch.from_numpy(a) for a in prepared)
        with torch.inference_mode():
            g_max, sigma = group_pool(f, g, neighbours)
        return [g_max.numpy(), g_centre.numpy(), sigma.numpy(), rest.numpy()]


def log_runner(model: LocalGraspModel, runtime: str | None = None, threads: int | None = None,
               persist: bool = False):
    """The callable that runs `model` on (K, N, 3) regions under `runtime` (None: `default_runtime()`); persist:
    keep the export in the cache folder (weights that come from a file)."""
    runtime = check_runtime(runtime) if runtime is not None else default_runtime()
    return OnnxLoG(model, threads, persist) if runtime == "onnx" else model.eval()


# ----------------------------------------------------------------------------------------------------------------
# The heatmap network


class _Probability(nn.Module):
    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x):
        return torch.sigmoid(self.net(x))


class OnnxHeatmap:
    """The heatmap network in ONNX Runtime, called as a heatmap model: `runner(depth, intrinsics, rgb=None)` gives
    `heatmap_net.predict_heatmap(net, depth, intrinsics, rgb)`."""

    def __init__(self, net, threads: int | None = None, persist: bool = False):
        from flexlog.heatmap_net import HeatmapNet

        check_runtime("onnx")
        if not isinstance(net, HeatmapNet):
            raise TypeError(f"OnnxHeatmap takes a HeatmapNet, got {type(net).__name__}")
        self.net = net.eval()
        self.config = net.config
        self.threads = int(threads or available_cores())
        key = weights_digest(net, "heatmap", net.config)
        self.session = session(_cached(f"heatmap-{key}", self._export, persist), self.threads)

    def _export(self) -> bytes:
        m = 2**self.config.levels
        x = torch.zeros((1, self.config.input_channels, 4 * m, 6 * m))
        return _export(_Probability(self.net), (x,), ["x"], ["p"], {"x": {0: "B", 2: "H", 3: "W"},
                                                                    "p": {0: "B", 2: "h", 3: "w"}})

    def __call__(self, depth: np.ndarray, intrinsics, rgb: np.ndarray | None = None) -> np.ndarray:
        from flexlog.heatmap_net import heatmap_input

        x, grid = heatmap_input(depth, intrinsics, self.config, rgb)
        p = self.session.run(None, {"x": x.numpy()[None]})[0][0, 0]
        return np.clip(grid.to_image(p), 0.0, 1.0)


def heatmap_runner(net, runtime: str | None = None, threads: int | None = None, persist: bool = False):
    """The heatmap model `select_centres` calls: an OnnxHeatmap for a HeatmapNet under the onnx runtime, else the
    net (or callable) itself."""
    from flexlog.heatmap_net import HeatmapNet

    runtime = check_runtime(runtime) if runtime is not None else default_runtime()
    return OnnxHeatmap(net, threads, persist) if runtime == "onnx" and isinstance(net, HeatmapNet) else net
