"""Normal-integration benchmarks (issue 3, item 7), called by ``microgeo bench measure``.

- ``diligent``: the nine DiLiGenT objects of ``../shared/data/diligent-normals`` integrated
  with the perspective log-depth formulation over their masks; mean absolute depth error
  (MADE, mm) after scaling the estimate by median(depth_gt / depth_est), beside the figures
  of that data's PROVENANCE.md (the plain least-squares k=0 figures are the fair comparison).
- ``synthetic``: a map of analytic height (a dome, Gaussian bumps, jittered lattices of pores
  and fine wrinkles, all separable so that any window is cheap to evaluate exactly), its
  normals generated analytically; time, peak memory and RMSE against the exact height. Each
  run is a subprocess so that its ``ru_maxrss`` is the integration's own. Goals at 16K: at
  most 20 s and 4 GiB.
- ``blend``: tiled against one direct float64 solve at 4K (2K quick), on the exact normals
  and on normals with noise (an inconsistent field): the error the multi-resolution split
  adds.

``run(args)`` returns a dict and prints nothing on stdout. ``args.quick``: 2K instead of 16K
and two DiLiGenT objects.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
DILIGENT = REPO.parent / "shared" / "data" / "diligent-normals"
PITCH_UM = 7.0
# PROVENANCE.md of diligent-normals: MADE in mm, perspective, with that work's reference code.
PUBLISHED_K2 = {"bear": 0.33, "buddha": 1.10, "cat": 0.07, "cow": 0.06, "goblet": 9.02, "harvest": 1.84,
                "pot1": 0.64, "pot2": 0.22, "reading": 0.26}
PUBLISHED_K0 = {"bear": 1.20, "buddha": 3.72, "cat": 1.60, "cow": 0.89, "goblet": 11.64, "harvest": 10.09,
                "pot1": 1.51, "pot2": 0.76, "reading": 6.62}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """No options of its own: ``--quick`` and ``--out`` come from ``microgeo bench``."""


def _log(msg: str) -> None:
    print(f"[integrate bench] {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- DiLiGenT


def load_diligent(obj: str, root: Path = DILIGENT) -> dict:
    """One DiLiGenT object as PROVENANCE.md describes it: normals (SPEC frame), mask, K, depth."""
    import cv2

    d = root / obj
    raw = cv2.imread(str(d / "normal_map.png"), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 3:
        raise ValueError(f"{d / 'normal_map.png'}: not a 16-bit RGB normal map")
    normals = raw[:, :, ::-1].astype(np.float64) / 65535.0 * 2.0 - 1.0
    m = cv2.imread(str(d / "mask.png"), cv2.IMREAD_UNCHANGED)
    mask = (m if m.ndim == 2 else m[:, :, 0]) > 0
    K = np.loadtxt(d / "K.txt")
    depth = np.load(d / "depth_gt.npz")["depth_gt"].astype(np.float64)
    return {"normals": normals, "mask": mask, "K": K, "depth_gt": depth}


def made(depth_est: np.ndarray, depth_gt: np.ndarray, mask: np.ndarray) -> float:
    """Mean absolute depth error after scaling the estimate by median(gt / est) (mm)."""
    sel = mask & np.isfinite(depth_gt) & (depth_est > 0)
    scale = np.median(depth_gt[sel] / depth_est[sel])
    return float(np.mean(np.abs(depth_gt[sel] - scale * depth_est[sel])))


def bench_diligent(objects: list[str] | None = None) -> dict:
    from services.integrate import integrate_normals

    if not DILIGENT.is_dir():
        return {"skipped": f"real data not available: {DILIGENT} is absent"}
    names = objects or sorted(p.name for p in DILIGENT.iterdir() if (p / "normal_map.png").exists())
    rows = {}
    for obj in names:
        data = load_diligent(obj)
        t0 = time.perf_counter()
        depth = integrate_normals(data["normals"], mask=data["mask"], intrinsics=data["K"])
        dt = time.perf_counter() - t0
        err = made(depth.astype(np.float64), data["depth_gt"], data["mask"])
        rows[obj] = {"made_mm": round(err, 3), "published_k0_mm": PUBLISHED_K0.get(obj),
                     "published_bini_k2_mm": PUBLISHED_K2.get(obj), "seconds": round(dt, 2),
                     "pixels": int(data["mask"].sum())}
        _log(f"diligent {obj}: MADE {err:.3f} mm (published k=0 {PUBLISHED_K0.get(obj)}) in {dt:.1f} s")
    mean = float(np.mean([r["made_mm"] for r in rows.values()]))
    pub = [PUBLISHED_K0[o] for o in rows if o in PUBLISHED_K0]
    return {"objects": rows, "mean_made_mm": round(mean, 3),
            "mean_published_k0_mm": round(float(np.mean(pub)), 3) if pub else None,
            "method": "perspective log-depth least squares over the mask (natural boundary)"}


# -------------------------------------------------------------------------- synthetic


class SyntheticSurface:
    """Analytic height (um) of a skin-like map, separable so that any window is cheap.

    z = dome + sum of Gaussian bumps + jittered lattices of Gaussian pores + fine wrinkles;
    every term is a product (or a sum of products) of a function of x and one of the row
    coordinate, so a window is a few small matrix products. ``window`` returns z and the
    exact slopes p = dz/dx, q = dz/dy (y up) for rows y0:y1, columns x0:x1.
    """

    def __init__(self, size: int, *, pitch_um: float = PITCH_UM, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.size, self.pitch = int(size), float(pitch_um)
        L = self.size * self.pitch
        self.L = L
        self.dome = 2000.0  # um over the map (mesostructure-like range)
        k = 48
        self.bc = rng.uniform(0, L, (k, 2))
        self.bs = rng.uniform(0.02, 0.15, k) * L
        self.ba = rng.uniform(50, 400, k) * rng.choice([-1, 1], k)
        # Pore lattices: spacing (px), radius sigma (px), depth (um), per-line jitter.
        self.pores = []
        for spacing, sigma, depth in ((41.0, 2.5, 20.0), (29.0, 2.0, 10.0), (67.0, 3.5, 30.0)):
            n = int(self.size / spacing) + 4
            jit_x = rng.uniform(-0.2, 0.2, n) * spacing
            jit_r = rng.uniform(-0.2, 0.2, n) * spacing
            off = rng.uniform(0, spacing, 2)
            self.pores.append((spacing * self.pitch, sigma * self.pitch, depth, jit_x * self.pitch,
                               jit_r * self.pitch, off * self.pitch))
        # Wrinkles: cos(w (x cos t + r sin t) + phi), wavelengths 10..60 px, 0.5..2 um.
        m = 12
        self.ww = 2 * np.pi / (rng.uniform(10, 60, m) * self.pitch)
        self.wt = rng.normal(0.6, 0.25, m)
        self.wp = rng.uniform(0, 2 * np.pi, m)
        self.wa = rng.uniform(0.5, 2.0, m)

    @staticmethod
    def _pulses(x, spacing, sigma, jitter, off):
        """Pulse train sum_n exp(-(x - c_n)^2 / 2 sigma^2) and its derivative."""
        n0 = np.floor((x - off) / spacing).astype(np.int64)
        f = np.zeros_like(x)
        df = np.zeros_like(x)
        for k in (-1, 0, 1, 2):
            n = np.clip(n0 + k, 0, len(jitter) - 1)
            c = off + (n0 + k) * spacing + jitter[n]
            g = np.exp(-((x - c) ** 2) / (2 * sigma * sigma))
            f += g
            df += -g * (x - c) / (sigma * sigma)
        return f, df

    def window(self, y0: int, y1: int, x0: int, x1: int):
        X = (np.arange(x0, x1) + 0.5) * self.pitch
        R = (np.arange(y0, y1) + 0.5) * self.pitch
        L = self.L
        # dome
        ax, ar = (X - L / 2) / (L / 2), (R - L / 2) / (L / 2)
        z = self.dome * (1 - ax[None, :] ** 2 - ar[:, None] ** 2)
        zx = np.broadcast_to(self.dome * (-2 * ax / (L / 2))[None, :], z.shape).copy()
        zr = np.broadcast_to(self.dome * (-2 * ar / (L / 2))[:, None], z.shape).copy()
        # bumps: (h x k) @ (k x w)
        gx = np.exp(-((X[:, None] - self.bc[None, :, 0]) ** 2) / (2 * self.bs ** 2))
        gr = np.exp(-((R[:, None] - self.bc[None, :, 1]) ** 2) / (2 * self.bs ** 2)) * self.ba
        dgx = gx * (-(X[:, None] - self.bc[None, :, 0]) / self.bs ** 2)
        dgr = gr * (-(R[:, None] - self.bc[None, :, 1]) / self.bs ** 2)
        z += gr @ gx.T
        zx += gr @ dgx.T
        zr += dgr @ gx.T
        # pores
        for spacing, sigma, depth, jx, jr, off in self.pores:
            px, dpx = self._pulses(X, spacing, sigma, jx, off[0])
            pr, dpr = self._pulses(R, spacing, sigma, jr, off[1])
            z -= depth * np.outer(pr, px)
            zx -= depth * np.outer(pr, dpx)
            zr -= depth * np.outer(dpr, px)
        # wrinkles: cos(a + b) = cos a cos b - sin a sin b, a from x, b from r
        a = X[:, None] * (self.ww * np.cos(self.wt))[None, :] + self.wp[None, :]
        b = R[:, None] * (self.ww * np.sin(self.wt))[None, :]
        ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
        wa = self.wa[None, :]
        kx = (self.ww * np.cos(self.wt))[None, :]
        kr = (self.ww * np.sin(self.wt))[None, :]
        z += (cb * wa) @ ca.T - (sb * wa) @ sa.T
        zx += (cb * wa) @ (-sa * kx).T - (sb * wa) @ (ca * kx).T
        zr += (-sb * kr * wa) @ ca.T - (cb * kr * wa) @ sa.T
        return z, zx, -zr  # q = dz/dy with y up = -dz/drow

    def normals(self, y0, y1, x0, x1, dtype=np.float32) -> np.ndarray:
        _, p, q = self.window(y0, y1, x0, x1)
        n = np.stack([-p, -q, np.ones_like(p)], axis=2)
        n /= np.linalg.norm(n, axis=2, keepdims=True)
        return n.astype(dtype)


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _maxrss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _strips(n: int, step: int):
    for y in range(0, n, step):
        yield y, min(n, y + step)


def _error_stats(surf: SyntheticSurface, read_rows, n: int, step: int = 512) -> dict:
    """RMSE of the estimate against the exact height, both with their mean removed."""
    s1 = 0.0
    zs = zs2 = 0.0
    cnt = 0
    zmin, zmax = np.inf, -np.inf
    emax = 0.0
    d_sum = 0.0
    # first pass: mean difference
    for y0, y1 in _strips(n, step):
        z, _, _ = surf.window(y0, y1, 0, n)
        h = read_rows(y0, y1).astype(np.float64)
        d_sum += float(np.sum(h - z))
        zs += float(z.sum())
        zs2 += float((z * z).sum())
        zmin, zmax = min(zmin, float(z.min())), max(zmax, float(z.max()))
        cnt += z.size
    off = d_sum / cnt
    for y0, y1 in _strips(n, step):
        z, _, _ = surf.window(y0, y1, 0, n)
        e = read_rows(y0, y1).astype(np.float64) - z - off
        s1 += float(np.sum(e * e))
        emax = max(emax, float(np.abs(e).max()))
    zstd = math.sqrt(max(zs2 / cnt - (zs / cnt) ** 2, 0.0))
    return {"rmse_um": math.sqrt(s1 / cnt), "max_abs_um": emax, "height_range_um": zmax - zmin,
            "height_std_um": zstd, "rmse_over_range": math.sqrt(s1 / cnt) / (zmax - zmin)}


def _child_synthetic(size: int, tile: int, mode: str, workdir: str) -> dict:
    """Runs in a subprocess: generate, integrate (timed, memory measured), score."""
    from services.integrate import integrate_file, integrate_normals, plan

    surf = SyntheticSurface(size)
    step = max(64, (1 << 22) // size)
    res = {"size": size, "tile": tile, "mode": mode, "plan": plan((size, size), tile)}
    if mode == "memory":
        t0 = time.perf_counter()
        normals = np.empty((size, size, 3), np.float32)
        for y0, y1 in _strips(size, step):
            normals[y0:y1] = surf.normals(y0, y1, 0, size)
        res["generate_s"] = round(time.perf_counter() - t0, 2)
        rss0, max0 = _rss_bytes(), _maxrss_bytes()
        c0, t0 = _cpu_s(), time.perf_counter()
        h = integrate_normals(normals, pixel_size_um=surf.pitch, tile=tile)
        res["integrate_s"] = round(time.perf_counter() - t0, 2)
        res["integrate_cpu_s"] = round(_cpu_s() - c0, 2)
        max1 = _maxrss_bytes()
        res["input_bytes"] = normals.nbytes
        res["output_bytes"] = h.nbytes
        res["rss_before_integration_gib"] = round(rss0 / 2**30, 3)
        res["peak_rss_process_gib"] = round(max1 / 2**30, 3)
        res["peak_rss_integration_own_gib"] = round((max1 - rss0) / 2**30, 3)
        res["generation_peak_gib"] = round(max0 / 2**30, 3)
        del normals
        res.update(_error_stats(surf, lambda a, b: h[a:b], size))
    else:  # file: the normals EXR is written by the parent's earlier child; integrate it
        src, dst = Path(workdir) / "normals.exr", Path(workdir) / "displacement.exr"
        rss0 = _rss_bytes()
        c0, t0 = _cpu_s(), time.perf_counter()
        integrate_file(src, dst, tile=tile)
        res["integrate_s"] = round(time.perf_counter() - t0, 2)
        res["integrate_cpu_s"] = round(_cpu_s() - c0, 2)
        max1 = _maxrss_bytes()
        res["rss_before_integration_gib"] = round(rss0 / 2**30, 3)
        res["peak_rss_process_gib"] = round(max1 / 2**30, 3)
        res["peak_rss_integration_own_gib"] = round((max1 - rss0) / 2**30, 3)
        res["normals_file_gib"] = round(src.stat().st_size / 2**30, 3)
        from services.exr_tiles import read_region

        res.update(_error_stats(surf, lambda a, b: read_region(dst, a, b, 0, size), size))
    return res


def _child_write_normals(size: int, workdir: str) -> dict:
    from services.exr_tiles import TiledExrWriter

    surf = SyntheticSurface(size)
    t0 = time.perf_counter()
    with TiledExrWriter(Path(workdir) / "normals.exr", size, size, 3, kind="normal",
                        pixel_size_um=surf.pitch) as w:
        for y0, y1 in _strips(size, 512):
            w.write_block(y0, 0, surf.normals(y0, y1, 0, size))
    return {"write_normals_s": round(time.perf_counter() - t0, 2)}


def _child_blend(size: int, tile: int, noise_deg: float) -> dict:
    """Tiled against one direct float64 solve of the whole map (exact and noisy normals)."""
    import services.integrate as integ
    from services.integrate.solvers import _solve_rect

    surf = SyntheticSurface(size, seed=1)
    n = surf.normals(0, size, 0, size, np.float64)
    rng = np.random.default_rng(2)
    out = {"size": size, "tile": tile}
    for label, sigma in (("exact", 0.0), (f"noise_{noise_deg:g}deg", np.deg2rad(noise_deg))):
        nn = n
        if sigma:
            nn = n + rng.normal(0, sigma, n.shape)
            nn /= np.linalg.norm(nn, axis=2, keepdims=True)
        t0 = time.perf_counter()
        direct = integ.integrate_normals(nn, pixel_size_um=surf.pitch, tile=max(size, 64)).astype(np.float64)
        t1 = time.perf_counter()
        tiled = integ.integrate_normals(nn, pixel_size_um=surf.pitch, tile=tile).astype(np.float64)
        t2 = time.perf_counter()
        d = (tiled - tiled.mean()) - (direct - direct.mean())
        z, _, _ = surf.window(0, size, 0, size)
        e_direct = (direct - direct.mean()) - (z - z.mean())
        out[label] = {"tiled_vs_direct_rms_um": float(np.sqrt(np.mean(d * d))),
                      "tiled_vs_direct_max_um": float(np.abs(d).max()),
                      "direct_vs_exact_rms_um": float(np.sqrt(np.mean(e_direct ** 2))),
                      "direct_s": round(t1 - t0, 2), "tiled_s": round(t2 - t1, 2)}
    # dtype: the same solve of the exact steps in float32 and float64 (why the coarse is float64)
    z, _, _ = surf.window(0, size, 0, size)
    gx, gy = np.diff(z, axis=1), np.diff(z, axis=0)
    for dt in (np.float32, np.float64):
        zz = _solve_rect(gx.astype(dt), gy.astype(dt), dt).astype(np.float64)
        e = (zz - zz.mean()) - (z - z.mean())
        out[f"single_dct_solve_{np.dtype(dt).name}_rms_um"] = float(np.sqrt(np.mean(e * e)))
    return out


def _spawn(kind: str, **kw) -> dict:
    cmd = [sys.executable, "-m", "microgeo.bench.integrate_bench", "--child", kind, "--kw", json.dumps(kw)]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=str(REPO), env=env, check=False)
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["child failed"])[-1]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(args: argparse.Namespace) -> dict:
    """All integration benchmarks; ``args.quick`` for a smoke run (2K, two objects)."""
    quick = bool(getattr(args, "quick", False))
    size = 2048 if quick else 16384
    out: dict = {"goals": {"time_s_16k": 20, "peak_gib_16k": 4},
                 "load_average_at_start": [round(x, 2) for x in os.getloadavg()]}
    _log("diligent-normals")
    out["diligent"] = bench_diligent(["cat", "pot2"] if quick else None)
    _log(f"synthetic {size}: in memory")
    out["synthetic_memory"] = _spawn("synthetic", size=size, tile=2048, mode="memory", workdir="")
    out_dir = getattr(args, "out", None)
    if out_dir:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="integrate-bench-", dir=out_dir) as tmp:
        fsize = 2048 if quick else 8192
        _log(f"synthetic {fsize}: file to file (streamed)")
        w = _spawn("write_normals", size=fsize, workdir=tmp)
        if "error" in w:
            out["synthetic_file"] = w
        else:
            out["synthetic_file"] = {**_spawn("synthetic", size=fsize, tile=2048, mode="file", workdir=tmp), **w}
    bsize = 1024 if quick else 4096
    _log(f"blend error at {bsize}")
    out["blend"] = _spawn("blend", size=bsize, tile=512 if quick else 1024, noise_deg=1.0)
    m = out["synthetic_memory"]
    if "integrate_s" in m:
        out["summary"] = {"size": size, "integrate_s": m["integrate_s"], "integrate_cpu_s": m["integrate_cpu_s"],
                          "peak_rss_integration_own_gib": m["peak_rss_integration_own_gib"],
                          "peak_rss_process_gib": m["peak_rss_process_gib"], "rmse_um": m["rmse_um"],
                          "meets_time_goal": size == 16384 and m["integrate_s"] <= 20,
                          "meets_memory_goal": size == 16384 and m["peak_rss_integration_own_gib"] <= 4}
    return out


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="integration benchmark (child process or standalone)")
    ap.add_argument("--child", choices=["synthetic", "write_normals", "blend"])
    ap.add_argument("--kw", default="{}")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.child:
        kw = json.loads(a.kw)
        fn = {"synthetic": _child_synthetic, "write_normals": _child_write_normals, "blend": _child_blend}[a.child]
        print(json.dumps(fn(**kw)))
        return 0
    print(json.dumps(run(a), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(_main())
