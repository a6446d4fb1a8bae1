"""Write the bundled example tip tracks: the forward model's step response, with noise.

    python examples/generate.py

One actuator.json and one tip CSV per paper diameter (8.5, 10.5 and 17 mm) at 1.5 V: 1 s at
rest, then a first-order rise (time constant 1.2 s) to the final helix, 30 fps for 11 s, with
0.02 mm of Gaussian tracking noise per axis. ``tests/test_examples.py`` checks that the
committed files are what this writes.
"""

from __future__ import annotations

import sys
from pathlib import Path

from pipeline.serialize import canonical_json
from pipeline.synthetic import PAPER_ACTUATORS, StepResponse, tip_track
from services.media.files import format_tip_csv

HERE = Path(__file__).resolve().parent
NOISE_MM = 0.02


def example_files() -> dict[str, bytes]:
    """Relative path → contents of every example file."""
    files = {}
    for seed, (diameter, actuator) in enumerate(sorted(PAPER_ACTUATORS.items())):
        name = f"{diameter:g}mm"
        t_s, tip, _ = tip_track(actuator, StepResponse(), noise_mm=NOISE_MM, seed=seed)
        files[f"{name}/actuator.json"] = canonical_json(actuator.to_dict()) + b"\n"
        files[f"{name}/tip.csv"] = format_tip_csv(t_s, tip)
    return files


def main(root: Path = HERE) -> None:
    for relative, data in example_files().items():
        path = root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        print(f"wrote {path.relative_to(root)}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
