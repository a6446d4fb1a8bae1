"""The paper's figures of a 600-frame run, and the comparison figure, against empty figures.

    .venv/bin/python bench/bench_figures.py

1. ``experiment_figures`` of a 20 s run of a 17 mm actuator at 30 fps (601 frames, 0.01 mm
   tracking noise), from its stored documents (JSON, as the export stage reads them): the
   three figures, each as PNG and SVG. Baseline, same run: the same six files of empty
   figures of the same sizes, through the same lock, style, PNG encoder and SVG writer — what
   the file formats cost before anything is drawn. Target (the export stage runs it for every
   job): well under 1 s.
2. ``comparison_figure`` of the three paper diameters, two runs each, as PNG, against an empty
   figure of its size.

Times are the best of five after a first, untimed call (which loads the fonts).
"""

from __future__ import annotations

import json
import time

from pipeline import figures
from pipeline.fit import fit_trajectory
from pipeline.model import reconstruct, reconstruction_document
from pipeline.serialize import canonical_json
from pipeline.synthetic import PAPER_ACTUATORS, StepResponse, tip_track

REPEATS = 5


def best_of(repeats: int, function, *args, **kwargs) -> tuple[float, object]:
    function(*args, **kwargs)
    best, result = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function(*args, **kwargs)
        best = min(best, time.perf_counter() - start)
    return best, result


def documents(diameter: float, voltage_v: float = 1.5, seed: int = 0) -> tuple[dict, dict, dict]:
    """Track, fit and reconstruction documents of a synthetic run, after a JSON round trip."""
    actuator = PAPER_ACTUATORS[diameter]
    response = StepResponse(voltage_v=voltage_v)
    t_s, tip, _ = tip_track(actuator, response, duration_s=20.0, noise_mm=0.01, seed=seed)
    fit = fit_trajectory(t_s, tip, onset_s=response.onset_s, voltage_v=voltage_v)
    track = {
        "frames": [
            {"t_s": t, "tip_mm": p, "lost": False}
            for t, p in zip(t_s.tolist(), tip.tolist(), strict=True)
        ]
    }
    rec = reconstruction_document(reconstruct(tip, actuator), t_s, actuator)
    return tuple(json.loads(canonical_json(doc)) for doc in (track, fit.to_dict(), rec))


def empty_figures(names: tuple[str, ...], formats: tuple[str, ...]) -> dict[str, bytes]:
    files = {}
    for name in names:
        files.update(figures._render(name, lambda figure: None, formats))
    return files


def main() -> None:
    track, fit, rec = documents(17.0)
    frames = len(track["frames"])
    seconds, files = best_of(
        REPEATS, figures.experiment_figures, track=track, fit=fit, reconstruction=rec
    )
    baseline, _ = best_of(REPEATS, empty_figures, figures.FIGURE_NAMES, figures.FORMATS)
    size = sum(len(data) for data in files.values())
    print(f"run of {frames} frames: {len(files)} files ({', '.join(files)}), {size / 1e6:.2f} MB")
    print(f"  experiment_figures: {seconds:6.3f} s  (target well under 1 s)")
    print(
        f"  the same {len(files)} files of empty figures: {baseline:6.3f} s "
        f"(baseline, same run); ratio {seconds / baseline:.1f}"
    )

    runs = {
        d: [figures.ComparisonRun.from_documents(*documents(d, seed=s)[1:]) for s in (0, 1)]
        for d in sorted(PAPER_ACTUATORS)
    }
    seconds, _ = best_of(REPEATS, figures.comparison_figure, runs, "png")
    baseline, _ = best_of(REPEATS, empty_figures, ("comparison",), ("png",))
    print(f"comparison of {len(runs)} diameters × 2 runs, PNG: {seconds:6.3f} s")
    print(
        f"  an empty figure of its size, PNG: {baseline:6.3f} s (baseline, same run); "
        f"ratio {seconds / baseline:.1f}"
    )


if __name__ == "__main__":
    main()
