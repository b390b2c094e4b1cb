"""Quality of the size deformation over 1,000 bodies across the ANSUR II range.

The bodies: 500 women and 500 men, sets of the 19 ANSUR II measurements drawn from a
multivariate normal with the mean and covariance of ANSUR II's women or men (so each is a
plausible body, not 19 independent dice), every measurement within +-3 SD, mapped to the
template as a fit maps survey values (`to_template`) and fitted on the mannequin of their sex
with best_effort
(the few the mannequin cannot reach exactly are kept: they stress the deformation most).
Each body is checked in its bind pose: no triangle turns over (face normal more than 90 deg
from the template's), the feet rest on the floor, the analytic normals agree with the
deformed surface's own, and the edges stretch within bounds. The figures are printed
(`pytest -s`).
"""

import numpy as np
import pytest
from scipy import sparse

from conftest import SHARED
from crowd.exchange import gltf_io
from crowd.exchange.resources import default_template_path
from crowd.sizing.anthropometry import ansur2_survey, survey_keys, survey_means, to_template
from crowd.sizing.body import build_model, deform
from crowd.sizing.fit import fit

BODIES = 500              # per sex
CHUNK = 100
FLOOR_TOL_MM = 1.0
NORMAL_TOL_DEG = 5.0       # per body, 95 % of the vertices within this
STRETCH_BOUNDS = (0.1, 8.0)  # edge length ratios beyond these: an edge collapsing or tearing

pytestmark = pytest.mark.skipif(not (SHARED / "data" / "ansur2").is_dir(),
                                reason="../shared/data/ansur2 not present (ANSUR II CSVs)")


def sample_targets(sex: str, n: int, seed: int) -> dict[str, np.ndarray]:
    """n correlated ANSUR II women or men within +-3 SD on every key."""
    real = survey_keys(ansur2_survey(sex), weight=False)
    keys = list(real)
    x = np.stack([real[k] for k in keys], axis=1)
    mean, cov, sd = x.mean(axis=0), np.cov(x.T), x.std(axis=0)
    rng = np.random.default_rng(seed)
    out = np.zeros((0, len(keys)))
    while out.shape[0] < n:
        s = rng.multivariate_normal(mean, cov, size=2 * n)
        out = np.concatenate([out, s[(np.abs(s - mean) <= 3 * sd).all(axis=1)]])
    return {k: out[:n, j] for j, k in enumerate(keys)}


@pytest.fixture(scope="module", params=["female", "male"])
def quality(request):
    tpl = gltf_io.load(default_template_path(request.param))
    model = build_model(tpl)
    targets = to_template(sample_targets(request.param, BODIES, seed=11),
                          model.measurer.as_dict(model.measurer.values),
                          survey_means(request.param))
    fitted = fit(model, targets, best_effort=True)
    tri = tpl.triangles.astype(np.int64)
    p0 = tpl.positions.astype(np.float64)
    f0 = np.cross(p0[tri[:, 1]] - p0[tri[:, 0]], p0[tri[:, 2]] - p0[tri[:, 0]])
    f0 /= np.linalg.norm(f0, axis=1, keepdims=True)
    edges = np.unique(np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]),
                              axis=1), axis=0)
    l0 = np.linalg.norm(p0[edges[:, 0]] - p0[edges[:, 1]], axis=1)
    v, t = tpl.num_vertices, tri.shape[0]
    # Area-weighted vertex normals (crowd.mesh.vertex_normals; the mannequin has no seams).
    corner = sparse.csr_matrix((np.ones(3 * t), (tri.ravel(), np.repeat(np.arange(t), 3))),
                               shape=(v, t))
    feet = model.segmentation.mask("foot_l") | model.segmentation.mask("foot_r")
    up = model.trunk.up
    rows = []
    for lo in range(0, BODIES, CHUNK):
        b = deform(model, fitted.params[lo:lo + CHUNK])
        p = b.positions
        n = p.shape[0]
        f = np.cross(p[:, tri[:, 1]] - p[:, tri[:, 0]], p[:, tri[:, 2]] - p[:, tri[:, 0]])
        cos = np.einsum("ntd,td->nt", f, f0) / np.linalg.norm(f, axis=-1)
        stretch = np.linalg.norm(p[:, edges[:, 0]] - p[:, edges[:, 1]], axis=-1) / l0
        vn = (corner @ f.transpose(1, 0, 2).reshape(t, 3 * n)).reshape(v, n, 3)
        vn = vn.transpose(1, 0, 2) / np.linalg.norm(vn.transpose(1, 0, 2), axis=-1,
                                                     keepdims=True)
        angle = np.degrees(np.arccos(np.clip((vn * b.normals).sum(-1), -1.0, 1.0)))
        rows.append(np.stack([cos.min(axis=1), stretch.min(axis=1), stretch.max(axis=1),
                              np.percentile(stretch, 99.9, axis=1),
                              np.percentile(angle, 95, axis=1), angle.max(axis=1),
                              (p[:, feet] @ up).min(axis=1) - model.floor], axis=1))
    q = np.concatenate(rows)
    print(f"\n{BODIES} {request.param} bodies ({fitted.converged.sum()} reached every target "
          f"within 1 mm): "
          f"worst face-normal cosine {q[:, 0].min():.3f}; edge stretch {q[:, 1].min():.3f} .. "
          f"{q[:, 2].max():.3f} (99.9th percentile per body at most {q[:, 3].max():.3f}); "
          f"normals: worst body's 95th percentile {q[:, 4].max():.2f} deg, worst vertex "
          f"{q[:, 5].max():.1f} deg; feet {1000 * q[:, 6].min():+.4f} .. "
          f"{1000 * q[:, 6].max():+.4f} mm from the floor")
    return q


def test_no_triangle_turns_over(quality):
    assert quality[:, 0].min() > 0.0


def test_edge_stretch_is_bounded(quality):
    assert quality[:, 1].min() > STRETCH_BOUNDS[0]
    assert quality[:, 2].max() < STRETCH_BOUNDS[1]


def test_feet_stay_on_the_floor(quality):
    assert np.abs(quality[:, 6]).max() * 1000.0 <= FLOOR_TOL_MM


def test_normals_follow_the_deformed_surface(quality):
    assert quality[:, 4].max() < NORMAL_TOL_DEG
