"""A partial request made into a plausible person: `{"body_height": 1700}` on the female mannequin.

    .venv/bin/python benchmarks/partial_request.py [--out benchmarks/partial_request.png]
        [--height 1700]

Draws, front and side, on one scale: the template; the body fitted with every key not asked
for held at the template's own value (what `crowd fit` did before: the height goes where the
other keys leave room, into the neck and head); and the body fitted with those keys predicted
from ANSUR II for a woman that tall (`crowd.sizing.anthropometry.template_targets`), which `crowd
fit` does now. Prints each body's length multipliers and their spread (largest over smallest).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from crowd.exchange import gltf_io
from crowd.exchange.png import write_png
from crowd.exchange.resources import default_template_path
from crowd.gpu.offscreen import render_meshes
from crowd.sizing.anthropometry import template_targets
from crowd.sizing.body import PARAMS, build_model
from crowd.sizing.export import avatar
from crowd.sizing.fit import fit
from crowd.view.camera import Camera

PANEL = (300, 560)  # pixels per view


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/partial_request.png"))
    ap.add_argument("--height", type=float, default=1700.0)
    args = ap.parse_args()
    tpl = gltf_io.load(default_template_path("female"))
    model = build_model(tpl)
    request = {"body_height": args.height}
    held = fit(model, request, best_effort=True)
    t = template_targets(request, model.measurer.as_dict(model.measurer.values), "female")
    predicted = fit(model, t.requested, best_effort=True, predicted=t.predicted)
    bodies = [("template", tpl), ("others held", avatar(model, held.params[0])),
              ("others predicted", avatar(model, predicted.params[0]))]
    lengths = [j for j, p in enumerate(PARAMS) if p.endswith("_length")]
    for name, f in (("others held", held), ("others predicted", predicted)):
        mult = f.params[0, lengths]
        print(f"{name}: " + ", ".join(f"{PARAMS[j]} {m:.3f}" for j, m in
                                      zip(lengths, mult, strict=True))
              + f"; spread {mult.max() / mult.min():.3f}")
    tallest = max((b for _, b in bodies), key=lambda b: np.ptp(b.positions[:, 1]))
    panels = []
    for view in ("front", "side"):
        cam = Camera.framing(tallest.positions.astype(np.float64), *PANEL, view=view)
        for _, b in bodies:
            panels.append(render_meshes(b.positions.astype(np.float64),
                                        b.normals.astype(np.float64), b.triangles, cam).rgb)
    rows = [np.concatenate(panels[:3], axis=1), np.concatenate(panels[3:], axis=1)]
    print(f"wrote {write_png(args.out, np.concatenate(rows, axis=0))} (left to right: "
          f"{', '.join(n for n, _ in bodies)}; front, then side; one camera each row)")


if __name__ == "__main__":
    main()
