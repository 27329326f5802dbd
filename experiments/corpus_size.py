"""GraspNet AP against the number of training shapes, from a detection benchmark run with one LoG per corpus size.

    python -m experiments.corpus_size --report runs/abl/report/report.json --out runs/abl/report/ap_vs_corpus_size.png \
        shapes50=50 shapes200=200 default=all

Each LABEL=SIZE names a `--ablation` variant of the benchmark (a LoG trained by `make ablation` on 200 scenes drawn
from SIZE corpus shapes; `all` = every training shape of the corpus). Plots FlexLoG-heatmap's AP per split against
the size, with the 95 % intervals over scenes and the baseline's AP as a dashed line, and writes the numbers beside
the plot as JSON.
"""

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def corpus_size_points(report: dict, sizes: dict[str, int]) -> dict[str, list[dict]]:
    """{split: [{"size", "label", "AP", "AP_ci95"}, ...] in increasing size} of the variants named in `sizes`."""
    points: dict[str, list[dict]] = {}
    for row in report["rows"]:
        name = row["detector"]
        if not (name.startswith("FlexLoG-heatmap [") and name.endswith("]")):
            continue
        label = name[len("FlexLoG-heatmap ["):-1]
        if label in sizes and row["AP"] is not None:
            points.setdefault(row["split"], []).append({"size": sizes[label], "label": label, "AP": row["AP"],
                                                        "AP_ci95": row.get("AP_ci95")})
    missing = set(sizes) - {p["label"] for ps in points.values() for p in ps}
    if missing:
        raise ValueError(f"the report has no FlexLoG-heatmap rows for {sorted(missing)}; its variants come from "
                         "benchmark_detection --ablation LABEL=LOG.pt")
    return {split: sorted(ps, key=lambda p: p["size"]) for split, ps in points.items()}


def plot(points: dict[str, list[dict]], baseline: dict[str, float], out: Path) -> None:
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for split, ps in points.items():
        x = [p["size"] for p in ps]
        line = ax.errorbar(x, [p["AP"] for p in ps], yerr=[p["AP_ci95"] or 0.0 for p in ps], marker="o",
                           capsize=3, label=split)
        if split in baseline:
            ax.axhline(baseline[split], color=line[0].get_color(), linestyle="--", linewidth=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("training shapes (log scale)")
    ax.set_ylabel("GraspNet AP (points)")
    ax.set_title("FlexLoG-heatmap AP against corpus size (dashed: antipodal baseline)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.corpus_size", description=__doc__.split("\n\n")[0])
    parser.add_argument("--report", type=Path, required=True, help="a benchmark_detection report.json")
    parser.add_argument("--out", type=Path, required=True, help="the plot (PNG); the numbers go beside it as .json")
    parser.add_argument("sizes", nargs="+", metavar="LABEL=SIZE", help="SIZE: a shape count, or 'all'")
    args = parser.parse_args(argv)
    if not args.report.is_file():
        parser.error(f"report not found: {args.report}")
    from station.objects.corpus import corpus_names

    sizes = {}
    for item in args.sizes:
        label, sep, size = item.partition("=")
        if not sep or not label or not (size == "all" or size.isdigit() and int(size) > 0):
            parser.error(f"sizes take LABEL=SIZE with SIZE a positive count or 'all', got {item!r}")
        sizes[label] = len(corpus_names("corpus")) if size == "all" else int(size)
    report = json.loads(args.report.read_text())
    try:
        points = corpus_size_points(report, sizes)
    except ValueError as e:
        parser.error(str(e))
    baseline = {r["split"]: r["AP"] for r in report["rows"] if r["detector"] == "antipodal" and r["AP"] is not None}
    plot(points, baseline, args.out)
    args.out.with_suffix(".json").write_text(json.dumps({"points": points, "baseline": baseline}, indent=2) + "\n")
    for split, ps in points.items():
        print(f"{split}: " + ", ".join(f"{p['size']} shapes {p['AP']:.1f}" for p in ps))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
