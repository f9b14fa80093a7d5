"""``microinspect bench markers``: a small marker's corners under print and camera effects, OpenCV's against the fit.

The navigation camera (640x480, 120 deg) sees the paper's 0.185 m marker at 2-3 m (11-17 px across), facing it
within about 10 degrees, ``--poses`` random poses per condition (seeded). The marker is rendered with the
project's renderer (0.5 px blur, textured background), then each condition adds effects of a real print and a
real camera, in this order:

* ``paper``: paper fibre and toner mottling, a multiplicative 5 % rms noise correlated over about a pixel;
* ``light``: uneven light, a soft spot (8 px) off the marker's centre and a 1 %/px gradient across it;
* ``blur``: defocus, a further Gaussian of 1 px; ``motion``: a 2 px linear motion blur;
* ``sharpen``: the camera's unsharp mask (amount 1, sigma 1 px): halos at the edges;
* ``gamma``: the camera's tone curve (1/2.2) on linear light;
* ``bayer``: a colour sensor (one colour per pixel, bilinear demosaic) read back as grey;
* ``noisy``: 4 grey levels of sensor noise instead of 1.5;
* ``jpeg``: JPEG at quality 80.

For each: the share of poses the detector finds, the median of the largest corner error of OpenCV's corners
(found at twice the resolution, as :func:`microinspect.calibration.markers.detect` does), the fit's residual
(RMS / black-white contrast), how many fits pass the trust limit
(:data:`microinspect.calibration.markers.MAX_FIT_RESIDUAL`) and the largest corner error of the accepted fits.
The truth is the marker's projection at its rendered pose.
"""

from __future__ import annotations

import json

import click
import numpy as np

from microinspect.bench import FiniteFloatRange

CONDITIONS = ("crisp", "paper", "light", "blur", "motion", "sharpen", "gamma", "bayer", "noisy", "jpeg",
              "paper+light+gamma+jpeg", "sharpen+gamma+jpeg", "paper+light+sharpen+gamma+jpeg",
              "bayer+paper+light+sharpen+gamma+jpeg+noisy")
_EFFECTS = ("crisp", "paper", "light", "blur", "motion", "sharpen", "gamma", "bayer", "noisy", "jpeg")


def _pose(rng, depth_m):
    from scipy.spatial.transform import Rotation

    from microinspect.geometry.transforms import RigidTransform

    R = Rotation.from_rotvec([np.pi, 0.0, 0.0]) * Rotation.from_rotvec(rng.normal(0.0, 0.15, 3))
    off = rng.uniform(-0.4, 0.4, 2)
    return RigidTransform(R.as_matrix(), [off[0] * depth_m, off[1] * depth_m, depth_m])


def apply_effects(img: np.ndarray, rng: np.random.Generator, centre_px, effects: set[str]) -> np.ndarray:
    """The rendered grey image with the named effects (see the module docstring), as uint8."""
    import cv2

    f = img.astype(np.float32)
    h, w = f.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    cu, cv = float(centre_px[0]), float(centre_px[1])
    if "paper" in effects:
        n = cv2.GaussianBlur(rng.normal(0.0, 1.0, f.shape).astype(np.float32), (0, 0), 0.8)
        f = f * (1.0 + 0.05 * n / (n.std() + 1e-9))
    if "light" in effects:
        spot = np.exp(-((u - cu - 6.0) ** 2 + (v - cv + 4.0) ** 2) / (2 * 8.0 ** 2))
        f = f * (0.75 + 0.5 * spot) * (1.0 + 0.01 * (u - cu))
    if "blur" in effects:
        f = cv2.GaussianBlur(f, (0, 0), 1.0)
    if "motion" in effects:
        k = np.zeros((5, 5), np.float32)
        cv2.line(k, (0, 3), (4, 1), 1.0, 1)
        f = cv2.filter2D(f, -1, k / k.sum())
    if "sharpen" in effects:
        f = f + 1.0 * (f - cv2.GaussianBlur(f, (0, 0), 1.0))
    if "gamma" in effects:
        f = 255.0 * (np.clip(f, 0.0, 255.0) / 255.0) ** (1.0 / 2.2)
    if "bayer" in effects:
        g = np.clip(f, 0.0, 255.0)
        mosaic = g.copy()
        mosaic[0::2, 0::2] *= 0.9   # blue sites
        mosaic[1::2, 1::2] *= 0.8   # red sites
        bgr = cv2.cvtColor(np.rint(mosaic).astype(np.uint8), cv2.COLOR_BayerBG2BGR)
        f = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    f = f + rng.normal(0.0, 4.0 if "noisy" in effects else 1.5, f.shape).astype(np.float32)
    out = np.clip(np.rint(f), 0, 255).astype(np.uint8)
    if "jpeg" in effects:
        _, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, 80])
        out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return out


def run_markers_bench(conditions=CONDITIONS, poses: int = 24, seed: int = 7,
                      max_residual: float | None = None) -> list[dict]:
    """One row per condition (see the module docstring); ``max_residual`` overrides the fit's trust limit."""
    from microinspect.calibration import markers as mk
    from microinspect.calibration.render import render_target
    from microinspect.calibration.targets import MarkerTarget
    from microinspect.geometry.camera import Intrinsics

    K = Intrinsics.from_hfov(640, 480, 120.0)
    target = MarkerTarget()
    rows = []
    for cond in conditions:
        effects = set(cond.split("+"))
        rng = np.random.default_rng(seed)
        found, e_cv, e_fit, ratios, accepted = 0, [], [], [], 0
        for _ in range(poses):
            T = _pose(rng, rng.uniform(2.0, 3.0))
            img = render_target(target, K, T, rng=rng, background="texture", blur_sigma_px=0.5)
            img = apply_effects(img, rng, K.project(T.t), effects)
            uv = mk._find_marker(img, target, 2)
            if uv is None:
                continue
            found += 1
            true = K.project(T.apply(target.corner_points()))
            e_cv.append(float(np.linalg.norm(mk._undistort(uv, K) - true, axis=1).max()))
            stats: dict = {}
            limit = mk.MAX_FIT_RESIDUAL if max_residual is None else max_residual
            fit = mk.refine_marker_corners(img, uv, target, K, stats=stats, max_residual=limit)
            if "residual_ratio" in stats:
                ratios.append(stats["residual_ratio"])
            if fit is not None:
                accepted += 1
                e_fit.append(float(np.linalg.norm(fit - true, axis=1).max()))

        def med(a):
            return float(np.median(a)) if a else float("nan")

        rows.append({"condition": cond, "poses": poses, "found": found, "opencv_err_px": med(e_cv),
                     "residual_ratio": med(ratios), "accepted": accepted, "fit_err_px": med(e_fit),
                     "fit_err_p90_px": float(np.percentile(e_fit, 90)) if e_fit else float("nan")})
    return rows


def format_table(rows: list[dict], max_residual: float | None = None) -> str:
    from microinspect.calibration.markers import MAX_FIT_RESIDUAL

    limit = MAX_FIT_RESIDUAL if max_residual is None else max_residual
    lines = [(f"small marker (0.185 m at 2-3 m in the 640x480 120 deg navigation camera, 11-17 px): OpenCV's "
              f"corners vs the photometric fit (trusted when residual/contrast <= {limit}); errors: "
              "median over poses of the largest corner error"),
             f"{'condition':<44}{'found':>7}{'opencv px':>10}{'resid/contr':>12}{'trusted':>8}{'fit px':>8}{'p90':>6}"]
    for r in rows:
        lines.append(f"{r['condition']:<44}{r['found']:>4d}/{r['poses']:<2d}{r['opencv_err_px']:>10.2f}"
                     f"{r['residual_ratio']:>12.3f}{r['accepted']:>8d}{r['fit_err_px']:>8.2f}"
                     f"{r['fit_err_p90_px']:>6.2f}")
    return "\n".join(lines)


def _conditions(text: str) -> tuple[str, ...]:
    names = tuple(c.strip() for c in text.split(",") if c.strip())
    bad = [c for c in names if not set(c.split("+")) <= set(_EFFECTS)]
    if bad or not names:
        raise click.BadParameter(f"unknown condition(s) {bad}; combine {', '.join(_EFFECTS)} with '+'",
                                 param_hint="--conditions")
    return names


@click.command("markers", context_settings={"max_content_width": 110})
@click.option("--conditions", default=",".join(CONDITIONS), show_default=True,
              help="Comma-separated conditions; each is effects joined by '+'.")
@click.option("--poses", type=click.IntRange(1, 200), default=24, show_default=True, help="Poses per condition.")
@click.option("--seed", type=click.IntRange(min=0), default=7, show_default=True, help="Seed of poses and noise.")
@click.option("--max-residual", type=FiniteFloatRange(0.0, 1.0), default=None,
              help="Trust limit of the fit (residual / contrast) instead of the shipped one, to see refused fits.")
def cli(conditions, poses, seed, max_residual):
    """Small-marker corners under print and camera effects: OpenCV's corners against the photometric fit."""
    rows = run_markers_bench(_conditions(conditions), poses=poses, seed=seed, max_residual=max_residual)
    click.echo(format_table(rows, max_residual))
    click.echo(json.dumps({"bench": "markers", "poses": poses, "seed": seed, "max_residual": max_residual,
                           "rows": rows}))
