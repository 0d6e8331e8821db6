"""Point-cloud denoising with IterativePFN: generalized patch stitching (SPEC section 2).

The pipeline is a chain of separable steps, so that a tiler can run them on overlapping tiles
of a huge cloud and stitch the tiles with the same argmax:

1. :func:`normalize` - unit-sphere coordinates, computed in float64;
2. :func:`plan_patches` - FPS seeds from index 0, kNN patches, extra seeds until every point
   lies in a patch;
3. :func:`filter_patches` - the network on batches of seed-centred patches;
4. :func:`patch_weights_for` + :func:`stitch_patches` - Gaussian weights, argmax stitching;
5. :meth:`Normalization.restore` - back to the input's coordinates, in float64.

:func:`denoise` runs them all.
"""

from __future__ import annotations

import copy
import functools
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ipfn_fast import ops
from ipfn_fast.geometry import (
    DENSITY_PATCH,
    Normalization,
    median_patch_radius,
    network_normalization,
    patch_frames,
    patch_scales,
    unit_sphere,
)
from ipfn_fast.interop import foreign_cloud
from ipfn_fast.nn.fast import FastIterativePFN
from ipfn_fast.nn.model import IterativePFN, told_noise
from ipfn_fast.nn.precision import PRECISIONS, resolve_precision
from ipfn_fast.outliers import keep_mask

__all__ = [
    "Normalization",
    "PatchPlan",
    "cap_displacement",
    "default_batch_size",
    "denoise",
    "filter_patches",
    "normalize",
    "patch_weights_for",
    "plan_patches",
    "resolve_model",
    "stitch_patches",
]

#: Default patch oversampling (``seed_k``) of :func:`denoise`: chosen by the quality/time
#: table of the development split (README, "Speed against quality"); the paper used 6.
DEFAULT_SEED_K = 4

#: ``guard="auto"`` with the shipped weights (README "Do no harm"): below this estimated noise
#: (std, fraction of the unit-sphere radius) every move is projected onto the output's local
#: normal and capped at :func:`auto_cap` estimated stds; above it the network's output is
#: kept as is. Chosen on the development split's do-no-harm grid: at 1 % noise projecting
#: and capping lowered the mean CD by 3-18 %, at 2 % it raised it by 1-2 %.
AUTO_GUARD_BELOW = 0.015
#: Below this estimated noise the shipped ``lownoise`` weights filter the cloud instead of
#: ``default`` (same architecture, trained with the noise-balanced loss): at 0.1-0.5 % noise
#: they leave 2.5-4.4x less excess CD, at 1-2.5 % ``default`` is better (README).
AUTO_LOW_NOISE_BELOW = 0.0075
#: Between these two estimated noise levels (fraction of the network's radius) the policy
#: runs on both sides of ``AUTO_LOW_NOISE_BELOW`` and returns the mean of the two outputs,
#: the ``default`` side's share rising linearly from 0 at the low edge to 1 at the high
#: edge (:func:`blend_share`); outside it, one side. An estimate near the threshold cannot
#: tell which side the cloud belongs to (at 0.75 % noise the development meshes at 10K read
#: 0.59-1.32 %), and where one side wins the other is rarely far behind, so the mean beats a
#: switch. Chosen on the 36 training meshes at 10K points, 0.5-1.25 % noise, both samplings
#: (``scripts/eval_blend_band.py``, ``docs/results/blend_band_v019.txt``): at 0.75 % the mean
#: CD fell 4.0 / 4.7 % (the 6 evaluation meshes: 2.4 / 4.0 %; at 50K 5.1 / 4.1 %), at 0.5 %
#: and 1 % 16 of 168 clouds read inside and move by -1.8 to +0.5 %. 0.5-1.1 % gained about
#: 1 % more at 1 %, where 70 of 84 clouds read inside it: twice the network's cost at the
#: paper protocol's main level. The same edges (``(AUTO_LOW_NOISE_BELOW,) * 2``) give the
#: switch. The network runs twice in the band (1.75x the time at 50K points,
#: ``benches/bench_blend.py``); a second pass takes the side its own residual reads on.
AUTO_BLEND_BAND = (0.006, 0.009)
#: Where the policy caps the moves, each point's cap also shrinks with the residual std of a
#: quadric fitted to its 12 nearest points (:func:`structure_weights`): full up to this
#: many noise stds, none from ``STRUCTURE_FREEZE`` on. Noise alone leaves about 1 std
#: (sqrt of chi-square(6) / 6: 98 % of balls below 2); far more is structure that the
#: sampling does not resolve (inner faces, many small parts, sharp features), which a
#: low-noise filter can only remove, so those points keep their place.
STRUCTURE_FULL = 2.0
STRUCTURE_FREEZE = 4.0
#: It applies to every cloud the policy projects (below ``AUTO_GUARD_BELOW``): on the
#: do-no-harm grid, applying it up to 1.5 % rather than 0.75 % lowered Poisson-disk 0.5 %
#: from 14.48 to 13.91 (the gear assembly 27.5 -> 24.0) and left 1 % as it was (33.64;
#: scan lines 24.10 -> 24.08).
#: On the first pass of a low-noise cloud (below ``STRUCTURE_KURTOSIS_BELOW``, where the
#: quadric half runs) the share also falls with the *shape* of the residuals of quadrics
#: fitted to each point's ``STRUCTURE_KURTOSIS_K`` nearest points (:func:`kurtosis_weights`):
#: Gaussian noise on a surface leaves a kurtosis m4 / m2^2 near 3 (one fit's median 2.5-2.8
#: on smooth training meshes at 0.25-0.5 % noise), structure closer than the spacing near 1
#: (the two faces of a 3 mm wall of a 355 mm tray, the facets of a rod, steps: medians
#: 1.4-2.0, 43-89 % of the points below 1.8 at 0.25 % noise, against 2-13 % on smooth
#: meshes). Full share from ``STRUCTURE_KURTOSIS_FULL``, none at ``STRUCTURE_KURTOSIS_FREEZE``
#: and below, linear between. Chosen on 12 training and validation meshes at 10K points,
#: 0-1 % noise, both samplings (README "Do no harm", v0.6; ``docs/results/kurtosis_share_v06.log``):
#: the rod at 0.1 % 2.85x -> 1.00x its input's CD (at noise 0 it moved 0.17 % of the radius,
#: now 0.000 %), the tray at 0.5 % 1.25x -> 1.01x, smooth meshes within 1.2 % (most
#: within 0.3 %), the 6 evaluation meshes within 0.5 %; unsmoothed
#: (one fit's kurtosis) cost smooth meshes 1-3 %, (2.0, 2.6) cost scan lines 1 % more for
#: less harm. Up to 1.5 % (``AUTO_GUARD_BELOW``) it held back moves that help: the box at
#: 1 % 1.06x -> 1.09x, scan lines 1.13x -> 1.18x.
STRUCTURE_KURTOSIS_K = 24
STRUCTURE_KURTOSIS_FULL = 2.4
STRUCTURE_KURTOSIS_FREEZE = 1.8
STRUCTURE_KURTOSIS_BELOW = AUTO_LOW_NOISE_BELOW
#: On that first pass the output is this share of the local quadrics' capped moves (a jet
#: smoothing of degree 2 over 12 neighbours, :func:`local_quadrics`) plus the rest of the
#: network's:
#: on 6 training and validation meshes at 10K points (Poisson-disk and scan lines, 0.1-1 %
#: noise) the mean of the two beat each alone at 0.25-1 % (scan lines 0.5 %: 7.74 against
#: 8.29 for the network and 8.17 for the quadrics; CGAL's jet, k = 12: 8.06); shares 0.35,
#: 0.65 and 0.8 were each within 2-6 % of it, better at one level and worse at another.
QUADRIC_SHARE = 0.5
#: ... and this share where the cap is below 1 std (noise under 0.2 %), with the quadrics'
#: moves capped at no less than ``QUADRIC_MIN_CAP`` stds (times the structure share): at
#: the lowest noise the quadric is the better half and half a std held it back. On the
#: same 6 meshes at 0.1 % noise: Poisson-disk 0.570 -> 0.538, scan lines 0.541 -> 0.502
#: (input 0.600 / 0.592); 0.25 % and 0.5 % within 0.2 %.
QUADRIC_SHARE_CLEANEST = 0.7
QUADRIC_MIN_CAP = 1.5
#: ... on the first pass of clouds that read below this (the low-noise weights' range).
#: Up to 1.5 % it helped at 10K points (scan lines 1 %: 24.08 -> 23.27) but at 50K, where
#: 12 neighbours span little more than the noise, it raised the paper protocol's CD (1 %:
#: 11.63 -> 12.49; on the second pass at 2.5 %: 23.79 -> 25.79).
QUADRIC_BELOW = AUTO_LOW_NOISE_BELOW
#: ... times ``min(1, r / QUADRIC_PATCH_RADIUS)`` for a cloud whose median 1000-point patch
#: has radius ``r`` in the network's units (``geometry.median_patch_radius``; 0.13-0.6 for
#: the development meshes at 10K points, median 0.34; 0.05-0.28 at 50K): the 12 neighbours
#: of a denser cloud span less, so the same noise is a larger share of what its quadrics
#: fit, and they follow it. On 24 training meshes at 50K points and 0.5 % noise
#: (``scripts/eval_guard_density.py --noise 0.005 --off QUADRIC_BELOW``, offsets 0 and 1)
#: the quadric half raised the CD on 21 (mean 5.650 with it, 5.557 without, 5.565 with this
#: rule applied to the logged CDs). With 0.3 the 10K do-no-harm grid keeps its decisions
#: but for 5 of its 252 clouds below 0.75 % (alligator at 0.5 %, the rod, the pocketed
#: plate): 3 better, 2 worse, none worse than its input
#: (``scripts/eval_quadric_flips.py``, ``docs/results/quadric_flips_10k_v010.log``).
QUADRIC_PATCH_RADIUS = 0.3
#: The weights the policy switches to there (a shipped name or a path; evaluation scripts
#: point it at a candidate to compare policies).
LOW_NOISE_MODEL = "lownoise"
#: The weights of ``model=None``, which the policy runs everywhere else (a shipped name or
#: a path). Only evaluation scripts change it, to judge a candidate ``default`` under the
#: whole policy (``scripts/eval_guard.py --policy-default``): passing the candidate as
#: ``model`` would turn the policy off, since its thresholds were chosen for the shipped
#: weights.
DEFAULT_MODEL = "default"
#: ``niters="auto"``: another pass of the whole policy where the output's estimated noise
#: (fraction of the radius) reads between these two. Chosen on the validation meshes (m60,
#: trim-star at 10K-50K points, 1-2.5 % noise, Poisson-disk and scan lines): outputs that
#: read 0.10-0.35 % gained nothing from a second pass (CD -0.1 to +3 %), those that read
#: 0.43 % and more gained 5-46 %. One pass left at most 1.45 % there (2.5 % input noise, the
#: top of the protocol); an output that still reads above 1.6 % holds structure that the
#: estimator takes for noise (thin parts, inner faces: chair_model, cycloidal), where a
#: second pass measured harm on the evaluation meshes (README "External iterations").
AUTO_REPEAT_ABOVE = 0.004
AUTO_REPEAT_BELOW = 0.016
#: ... and only where the input read below this: the top of the training noise (3 %; the
#: validation inputs read at most 2.77 %). Inputs that read more are beyond what the weights
#: learnt, or structure read as noise (cycloidal's inner faces read 3.4 % at 1 % noise, and a
#: second pass on its output measured +31 % CD on the evaluation meshes).
AUTO_REPEAT_INPUT_BELOW = 0.03
#: ... and only where the residual reads below this share of the level the first pass used:
#: a filter leaves less noise than it was given, so a residual that reads as much is
#: structure (a thin-walled box at 0.25 % noise, told its true noise: 1.4 % after one pass,
#: and a second pass made its CD 6.7x the input's). Where a second pass helped on the
#: validation meshes the residual read 0.28-0.71x the input's estimate.
AUTO_REPEAT_SHARE = 1.0
#: Queries of the residual's noise estimate: a quarter of the default (50 against 147 ms at
#: 50K points; on the 1 % benchmark torus the reading moved from 0.97 % to 0.96 %), so that
#: the check costs under 1 % of a pass.
RESIDUAL_QUERIES = 250
#: At most this many passes with ``niters="auto"`` (a third was not measured).
AUTO_MAX_PASSES = 2
#: ``niters="auto"``'s second pass where the ``default`` weights learnt their own (trained
#: with ``ipfn-fast train --self-pass``, on patches cut from their own first pass's
#: output): that network alone, told the residual's reading, without the projection, caps
#: and quadric half that the policy gives the passes of weights that did not (what it was
#: trained on is its raw output). "auto": where the default's training config has
#: ``self_pass > 0``; True / False force it either way (evaluation scripts). Only where the
#: first pass ran ``default`` (noise read at or above ``AUTO_LOW_NOISE_BELOW``); the
#: repeat test that decides a second pass is the same.
OWN_SECOND_PASS: bool | str = "auto"
#: Neighbours of the PCA normals of the projection.
NORMAL_K = 16
#: ``guard="auto"``: where the first pass read below this (the band the policy projects
#: and caps), the finished output's moves are shortened by their neighbours' shared part
#: (:func:`coherence_revert`): what is left there is bias (smoothed edges and small parts)
#: more than noise. Scaled down for dense clouds as the quadric half is
#: (:func:`coherence_below`): the neighbours then span little more than the noise, and
#: the output's own left-over noise reads as a shared move. 0 turns it off (evaluation
#: scripts compare both).
COHERENCE_BELOW = AUTO_GUARD_BELOW
#: ... with this many neighbours, both for the mean move and for the sums of rho.
COHERENCE_K = 16
#: Neighbours of the quadric fits of :func:`structure_weights` (6 unknowns, 6 left over).
NORMAL_K_STRUCTURE = 12

PAPER_SUPPORT = 1.0 / 3.0  # r_s = r / 3 (paper text); the published code uses r_s = r (1.0).


def normalize(points: np.ndarray, num_threads: int = -1) -> tuple[np.ndarray, Normalization]:
    """The network's normalisation (:func:`ipfn_fast.geometry.network_normalization`: the
    unit sphere, or a larger scale for clouds denser than training's) in float64, then one
    cast to float32.

    Args:
        points: ``(N, 3)`` finite float array, any units.
        num_threads: Rust threads, -1 = all cores.

    Returns:
        ``(unit (N, 3) float32, Normalization)``.

    Raises:
        ValueError: all points are identical (zero extent).
    """
    norm = network_normalization(points, num_threads=num_threads)
    return norm.apply(points).astype(np.float32), norm


@dataclass
class PatchPlan:
    """Patches of a (unit-sphere) cloud.

    Attributes:
        seeds: ``(R,)`` int64 seed indices (FPS seeds first, then any coverage seeds).
        indices: ``(R, P)`` int64 member indices of every patch, the seed in column 0.
        sq_dists: ``(R, P)`` float32 squared distance of every member to its seed.
        num_fps_seeds: how many of the seeds came from FPS (the rest guarantee coverage).
    """

    seeds: np.ndarray
    indices: np.ndarray
    sq_dists: np.ndarray
    num_fps_seeds: int

    @property
    def num_patches(self) -> int:
        return int(self.indices.shape[0])

    @property
    def patch_size(self) -> int:
        return int(self.indices.shape[1])


def plan_patches(unit: np.ndarray, patch_size: int = 1000, seed_k: float = DEFAULT_SEED_K,
                 num_threads: int = -1) -> PatchPlan:
    """FPS seeds, kNN patches, and extra seeds until every point lies in some patch.

    R = floor(seed_k * N / P) seeds by farthest point sampling from index 0 (at least one);
    a cloud of at most ``patch_size`` points is one patch of all its points, seeded at 0.
    Points that no patch reaches (isolated outliers, thin gaps) get patches of their own:
    in rounds, FPS picks about ``seed_k * uncovered / P`` new seeds among the uncovered
    points (at least one), until none is left. Every round covers at least its seeds, so it
    terminates, and all choices are deterministic.

    Args:
        unit: ``(N, 3)`` float32 unit-sphere points.
        patch_size: P, points per patch (capped at N).
        seed_k: patch oversampling factor (6 in the paper).
        num_threads: Rust threads, -1 = all cores.
    """
    n = unit.shape[0]
    size = min(int(patch_size), n)
    tree = ops.KDTree(unit, num_threads)
    if size == n:
        seeds = np.zeros(1, dtype=np.int64)
    else:
        num_seeds = max(1, math.floor(seed_k * n / size))
        # FPS on the KD-tree that also answers the patch queries: one tree per plan.
        seeds = tree.farthest_point_sampling(num_seeds, start=0)
    indices, sq_dists = tree.build_patches(seeds, size)
    num_fps = len(seeds)
    covered = np.zeros(n, dtype=bool)
    covered[indices.ravel()] = True
    while not covered.all():
        uncovered = np.flatnonzero(~covered)
        count = min(len(uncovered), max(1, math.ceil(seed_k * len(uncovered) / size)))
        pick = ops.farthest_point_sampling(unit[uncovered], count, start=0,
                                           num_threads=num_threads)
        new_seeds = uncovered[pick]
        new_indices, new_sq = tree.build_patches(new_seeds, size)
        covered[new_indices.ravel()] = True
        seeds = np.concatenate([seeds, new_seeds])
        indices = np.concatenate([indices, new_indices])
        sq_dists = np.concatenate([sq_dists, new_sq])
    return PatchPlan(seeds=seeds, indices=indices, sq_dists=sq_dists, num_fps_seeds=num_fps)


def default_batch_size(device: torch.device, patch_size: int) -> int:
    """Patches per network call: bounds memory (about 2 MB per 1000-point patch and layer on
    the CPU's chunked path; the GPU path materialises ``(B P k, 512)`` edge tensors, about
    0.25 GB per patch for the paper model)."""
    scale = max(1, 1000 // max(1, patch_size))
    return (32 if device.type == "cuda" else 8) * scale


def filter_patches(network: torch.nn.Module, unit: np.ndarray, plan: PatchPlan,
                   batch_size: int | None = None, device: torch.device | str = "cpu",
                   progress: bool = False, cpu_workers: int | None = None,
                   autocast_dtype: torch.dtype = torch.float32,
                   noise: float | None = None) -> np.ndarray:
    """Run the network on every patch; returns filtered members in unit-sphere coordinates.

    Each patch is translated so its seed is the origin, scaled to the model's
    ``config.patch_radius`` (when it has one), turned into its principal frame (when
    ``config.frame`` is ``"pca"``), filtered, and mapped back. A noise-conditioned network
    (``config.noise_input``) is given ``noise`` per patch, scaled with the patch.

    On the CPU the fused network runs batches in ``cpu_workers`` threads with one torch
    thread each, instead of splitting every op over all cores: an EdgeConv forward is
    hundreds of mid-sized ops, and with intra-op threads each one waits at a barrier for
    the slowest core, which measured 2-5x slower than one thread on a shared 2-core
    machine. Whole batches per thread need no barriers (torch releases the GIL inside
    ops), and every patch is computed by the same serial kernels whatever the worker
    count, so the output does not depend on it. The workers are threads of this call
    that set their own intra-op thread count (OpenMP's and MKL's counts are per thread),
    so the caller's threads and every other thread of the process keep their setting:
    safe to call from several threads at once (a server, a Dask worker).

    On CUDA the host keeps building and uploading the next batch while the GPU runs (kernel
    launches are asynchronous; results stay on the device until the end); the first
    layer's xyz graph is computed on the host by the Rust core, also overlapped.

    Args:
        network: an :class:`IterativePFN` or :class:`FastIterativePFN` on ``device``.
        unit: ``(N, 3)`` float32 unit-sphere points.
        plan: the patches (:func:`plan_patches`).
        batch_size: patches per network call (None: :func:`default_batch_size`).
        device: where the network runs.
        progress: show a tqdm bar over patches.
        cpu_workers: CPU threads for the fused network (None: ``torch.get_num_threads()``).
        autocast_dtype: for the plain module only (the fused network carries its own
            precision, :meth:`FastIterativePFN.with_precision`): run it under autocast.
        noise: the cloud's noise std in the units of ``unit``; required for a
            noise-conditioned network, refused for any other.

    Returns:
        ``(R, P, 3)`` float32 filtered patch members (seed added back).
    """
    device = torch.device(device)
    num_patches, size = plan.indices.shape
    batch_size = int(batch_size or default_batch_size(device, size))
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    fast = isinstance(network, FastIterativePFN)
    k = network.config.k
    radius = network.config.patch_radius
    frame = network.config.frame
    if network.config.noise_input != (noise is not None):
        raise ValueError("noise must be given for a noise-conditioned network "
                         "(config.noise_input) and only for one")
    if noise is not None and not (math.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a finite std >= 0, got {noise!r}")
    if noise is not None:  # (capped at the top of what the network was trained to be told)
        noise = told_noise(network.config, noise)
    out = torch.empty((num_patches, size, 3), dtype=torch.float32, device=device)
    starts = range(0, num_patches, batch_size)
    workers = max(1, int(cpu_workers or torch.get_num_threads()))
    # On the CPU the network always runs in worker threads of this call (even just one), so
    # that their thread setting never touches the caller's thread: the fused network in
    # ``workers`` threads of one torch thread each, the plain module in one thread of
    # ``workers`` torch threads.
    threaded = device.type == "cpu"
    pool_size, torch_threads = (min(workers, len(starts)), 1) if fast else (1, workers)

    def run_batch(start: int) -> int:
        stop = min(num_patches, start + batch_size)
        seeds_xyz = unit[plan.seeds[start:stop]]
        rel = unit[plan.indices[start:stop]] - seeds_xyz[:, None, :]
        stds = None if noise is None else np.full(stop - start, noise, dtype=np.float32)
        if radius is not None:
            # The network sees every patch at the radius it was trained on.
            scales = patch_scales(plan.sq_dists[start:stop], radius)
            rel /= scales[:, None, None]
            if stds is not None:  # ... and its noise in the same units
                stds = stds / scales.astype(np.float32)
        stds = None if stds is None else torch.from_numpy(stds)
        frames = None
        if frame == "pca":
            # The network sees every patch in its principal frame (normal along z) ...
            frames = patch_frames(rel)
            rel = np.ascontiguousarray(np.matmul(rel, frames))
        patches = torch.from_numpy(rel)
        with torch.inference_mode():
            if fast:
                # The first (xyz) graph comes from the Rust core on the host: on CUDA this
                # overlaps with the GPU still working on the previous batch.
                first = torch.from_numpy(
                    ops.feature_knn(patches.numpy(), k, num_threads=1 if threaded else -1))
                if device.type == "cuda":
                    patches = patches.pin_memory().to(device, non_blocking=True)
                    first = first.pin_memory().to(device, non_blocking=True)
                filtered = network(patches, first_index=first,
                                   noise=None if stds is None else stds.to(device))
            else:
                with torch.autocast(device.type, dtype=autocast_dtype,
                                    enabled=autocast_dtype != torch.float32):
                    filtered = network(patches.to(device),
                                       noise=None if stds is None else stds.to(device)).float()
            if frames is not None:  # ... and its output is turned back.
                filtered = torch.matmul(filtered.float(), torch.from_numpy(frames).to(device).transpose(1, 2))
            if radius is not None:
                filtered = filtered * torch.from_numpy(scales).to(device)[:, None, None]
            seeds_t = torch.from_numpy(seeds_xyz).to(device, non_blocking=True)
            out[start:stop] = filtered + seeds_t[:, None, :]
        return stop - start

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=num_patches, unit="patch", desc="denoise")
    try:
        if threaded:
            with ThreadPoolExecutor(max_workers=max(1, pool_size), initializer=torch.set_num_threads,
                                    initargs=(torch_threads,)) as pool:
                for done in pool.map(run_batch, starts):
                    if bar is not None:
                        bar.update(done)
        else:
            for start in starts:
                done = run_batch(start)
                if bar is not None:
                    bar.update(done)
    finally:
        if bar is not None:
            bar.close()
    return out.cpu().numpy()


def patch_weights_for(plan: PatchPlan, support: float = PAPER_SUPPORT,
                      num_threads: int = -1) -> np.ndarray:
    """``(R, P)`` stitching weights ``exp(-d^2 / (support * r)^2)``, r = patch radius."""
    return ops.patch_weights(plan.sq_dists, support, num_threads=num_threads)


def stitch_patches(plan: PatchPlan, weights: np.ndarray, values: np.ndarray, n_points: int,
                   num_threads: int = -1) -> np.ndarray:
    """Argmax stitching: ``(N, C)`` values, row i from the patch where i weighs most.

    Raises:
        RuntimeError: a point lies in no patch (cannot happen with :func:`plan_patches`).
    """
    stitched, owner = ops.stitch(plan.indices, weights, values, n_points, num_threads=num_threads)
    if (owner < 0).any():
        raise RuntimeError(f"{int((owner < 0).sum())} points lie in no patch; plan_patches "
                           "should have added seeds for them")
    return stitched


def _model_cache_key(path: Path) -> tuple[str, float]:
    weights = path.with_suffix(".safetensors")
    return str(weights), weights.stat().st_mtime


@functools.lru_cache(maxsize=8)
def _load_fused(key: tuple[str, float], dtype: torch.dtype = torch.float32) -> FastIterativePFN:
    """The fused network of a weights file (cached by path and mtime), in ``dtype``."""
    from ipfn_fast.weights import load_model

    if dtype != torch.float32:
        return _load_fused(key).with_precision(dtype)
    return FastIterativePFN.from_model(load_model(key[0]))


def resolve_model(model: Any = None, fast: bool = True) -> torch.nn.Module:
    """None (:data:`DEFAULT_MODEL`: the shipped "default"), a name, a path, an IterativePFN
    or a FastIterativePFN -> the network to run (fused unless ``fast=False``; the caller's
    model is never modified)."""
    from ipfn_fast.weights import load_model, resolve_weights_path

    if isinstance(model, FastIterativePFN):
        return model
    if model is None:
        model = DEFAULT_MODEL
    if isinstance(model, (str, os.PathLike)):
        if not fast:
            return load_model(model)
        return _load_fused(_model_cache_key(resolve_weights_path(model)))
    if isinstance(model, IterativePFN):
        if fast:
            return FastIterativePFN.from_model(model)
        if model.training:
            raise ValueError("model is in training mode (BatchNorm would use batch statistics); "
                             "call model.eval() first or use fast=True")
        return model
    raise ValueError(f"model must be None, a weights name or path, or an IterativePFN, "
                     f"got {type(model).__name__}")


def _as_numpy64(points: Any) -> tuple[np.ndarray, str, Any]:
    """Input -> (float64 copy, kind, dtype) where kind is "numpy" or "torch" (the output is
    given back as the input's type and dtype); the conversion is :func:`ops._to_numpy`."""
    is_torch = isinstance(points, torch.Tensor)
    arr = ops._to_numpy(points, "points")
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"points must be a real numeric array, got dtype {arr.dtype}")
    if is_torch:
        return arr.astype(np.float64, copy=True), "torch", points.dtype
    return arr.astype(np.float64, copy=True), "numpy", arr.dtype


def cap_displacement(before: np.ndarray, after: np.ndarray, max_move) -> np.ndarray:
    """``after`` with every point's move from ``before`` shortened to at most ``max_move``
    (same units; a number, or ``(N, 1)`` per point), direction kept: the ``guard`` of
    :func:`denoise`. ``(N, 3)`` in and out."""
    step = after - before
    length = np.linalg.norm(step, axis=1, keepdims=True)
    return before + step * np.minimum(1.0, max_move / np.maximum(length, 1e-300))


def auto_cap(relative_noise: float) -> float:
    """The cap of ``guard="auto"``, in noise stds, for a noise std ``relative_noise``
    (fraction of the unit-sphere radius): 0.5 at 0.1 % and below, +0.5 per doubling, 2 from
    0.8 % on. The cleaner the cloud, the less the network's moves are worth: on the
    development split's grid the best cap was about 0.5 at 0.1 % noise, 1 at 0.25 %, 1.5-2
    at 0.5 % and 2 at 1 % (README "Do no harm"); below the training range (0.05 %, e.g.
    airborne LiDAR tiles at 0.01 %) a move of half the noise is all the evidence allows."""
    steps = math.log2(max(relative_noise, 1e-12) / 0.001)
    return float(min(2.0, max(0.5, 0.5 + 0.5 * steps)))


def local_quadrics(unit: np.ndarray, num_threads: int = -1,
                   neighbours: tuple[np.ndarray, np.ndarray] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Quadric height fits over every point's ``NORMAL_K_STRUCTURE`` (12) nearest points (PCA
    frame, least squares, in the Rust core): each point moved along the fit's normal onto
    its fit (a jet smoothing of degree 2, the classical half of the policy's output), and
    the fit's residual std.

    Args:
        unit: ``(N, 3)`` float32 points, N >= 12.
        neighbours: ``ops.knn(unit, unit, k)`` for some k >= 12, if already computed (the
            fits take its first 12 columns).

    Returns:
        ``(N, 3)`` float32 projected points and ``(N,)`` float64 residual stds, in the units
        of ``unit``.
    """
    from ipfn_fast import _core

    k = NORMAL_K_STRUCTURE
    idx, d2 = neighbours if neighbours is not None else ops.knn(unit, unit, k,
                                                                num_threads=num_threads)
    projected, variance = _core.quadric_projections(unit, unit, idx, d2, np.float32(0.0), k,
                                                    ops._threads(num_threads))
    return projected, np.sqrt(np.asarray(variance, dtype=np.float64))


def structure_weights(unit: np.ndarray, relative_noise: float, num_threads: int = -1,
                      residual: np.ndarray | None = None) -> np.ndarray:
    """Per-point share of the policy's cap, in [0, 1]: 1 where the quadric fitted to a
    point's 12 nearest neighbours leaves a residual std of at most ``STRUCTURE_FULL`` noise
    stds, 0 from ``STRUCTURE_FREEZE`` on, linear between.

    Args:
        unit: ``(N, 3)`` float32 points in the unit where ``relative_noise`` is measured.
        relative_noise: the noise std in that unit (> 0).
        residual: the fits' residual stds (:func:`local_quadrics`), if already computed.

    Returns:
        ``(N,)`` float64 weights (all 1 for fewer than 12 points: nothing to fit).
    """
    n = unit.shape[0]
    if n < NORMAL_K_STRUCTURE or relative_noise <= 0:
        return np.ones(n)
    if residual is None:
        residual = local_quadrics(unit, num_threads)[1]
    ratio = residual / relative_noise
    return np.clip((STRUCTURE_FREEZE - ratio) / (STRUCTURE_FREEZE - STRUCTURE_FULL), 0.0, 1.0)


def kurtosis_weights(unit: np.ndarray, num_threads: int = -1,
                     neighbours: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Per-point share of the policy's cap from the shape of the local residuals, in [0, 1]:
    the kurtosis m4 / m2^2 of the residuals of a quadric height fit over each point's
    ``STRUCTURE_KURTOSIS_K`` (24) nearest points (Rust ``normals::quadric_moments``),
    averaged over the same neighbours; 1 from
    ``STRUCTURE_KURTOSIS_FULL`` (noise-like residuals) on, 0 at ``STRUCTURE_KURTOSIS_FREEZE``
    and below (two sheets, facets or steps in the neighbourhood), linear between.

    Args:
        unit: ``(N, 3)`` float32 points (any unit: the kurtosis has none).
        neighbours: ``ops.knn(unit, unit, STRUCTURE_KURTOSIS_K)``, if already computed.

    Returns:
        ``(N,)`` float64 weights (all 1 for fewer than ``STRUCTURE_KURTOSIS_K`` points; 1 where
        a fit leaves no residual at all: nothing to tell noise from structure).
    """
    from ipfn_fast import _core

    n = unit.shape[0]
    k = STRUCTURE_KURTOSIS_K
    if n < k:
        return np.ones(n)
    idx, d2 = neighbours if neighbours is not None else ops.knn(unit, unit, k,
                                                                num_threads=num_threads)
    _, kurtosis = _core.quadric_moments(unit, idx, d2, np.float32(0.0), k, ops._threads(num_threads))
    kurtosis = np.where(np.isfinite(kurtosis), kurtosis, STRUCTURE_KURTOSIS_FULL)
    # One fit's kurtosis over 24 residuals scatters widely under noise alone (10 % of the
    # points of smooth meshes below 2); structure is as wide as a neighbourhood, so the
    # mean over the same 24 neighbours keeps it and leaves noise near its mean.
    kurtosis = kurtosis[idx].mean(axis=1)
    return np.clip((kurtosis - STRUCTURE_KURTOSIS_FREEZE)
                   / (STRUCTURE_KURTOSIS_FULL - STRUCTURE_KURTOSIS_FREEZE), 0.0, 1.0)


def blend_share(relative_noise: float) -> float:
    """The share of the ``default`` side in ``guard="auto"``'s output for a cloud whose noise
    std reads ``relative_noise`` (fraction of the network's radius): 0 below
    ``AUTO_BLEND_BAND`` and 1 above it (below and above ``AUTO_LOW_NOISE_BELOW`` where the
    band is empty), linear in between."""
    low, high = AUTO_BLEND_BAND
    if low < relative_noise < high:
        return (relative_noise - low) / (high - low)
    return 0.0 if relative_noise < AUTO_LOW_NOISE_BELOW else 1.0


def quadric_half_below(patch_radius: float) -> float:
    """The noise std (fraction of the network's radius) below which the policy's first pass
    averages in the local quadrics, for a cloud whose median 1000-point patch has radius
    ``patch_radius`` (network units): ``QUADRIC_BELOW`` (0.75 %) for patches of
    ``QUADRIC_PATCH_RADIUS`` (0.3) and wider, proportionally less for denser clouds (0.375 %
    at 0.15, a typical 50K-point cloud)."""
    return QUADRIC_BELOW * _density_share(patch_radius)


def _density_share(patch_radius: float) -> float:
    """``min(1, patch_radius / QUADRIC_PATCH_RADIUS)``: how far the low-noise steps reach on
    a cloud this dense (1 for patches of 0.3 and wider, network units)."""
    return min(1.0, max(float(patch_radius), 0.0) / QUADRIC_PATCH_RADIUS)


def coherence_below(patch_radius: float) -> float:
    """The noise std (fraction of the network's radius) below which ``guard="auto"`` ends
    with :func:`coherence_revert`, for a cloud whose median 1000-point patch has radius
    ``patch_radius`` (network units): ``COHERENCE_BELOW`` (1.5 %) for patches of
    ``QUADRIC_PATCH_RADIUS`` (0.3) and wider, proportionally less for denser clouds. The
    same ratio of noise to spacing as :func:`quadric_half_below`."""
    return COHERENCE_BELOW * _density_share(patch_radius)


def auto_bound(relative_noise: float) -> float:
    """The farthest a point moves under ``guard="auto"`` in one pass, in noise stds, for a
    noise std ``relative_noise`` below ``AUTO_GUARD_BELOW`` (fraction of the network's
    radius): the cap :func:`auto_cap`, or below ``QUADRIC_BELOW`` the weighted mean of it
    (the network's half) and the quadrics' cap (at least ``QUADRIC_MIN_CAP``): 1.2 at 0.1 %.
    The structure share only lowers it, and so does a dense cloud's lower
    :func:`quadric_half_below` (its bound is then :func:`auto_cap`)."""
    cap = auto_cap(relative_noise)
    if not 0 < relative_noise < QUADRIC_BELOW:
        return cap
    weight, stds = _quadric_half(relative_noise)
    return (1.0 - weight) * cap + weight * stds


def _quadric_half(relative_noise: float) -> tuple[float, float]:
    """The quadric half's share of the output and its cap in noise stds (before the
    structure share) at a noise std ``relative_noise``: ``QUADRIC_SHARE``, or
    ``QUADRIC_SHARE_CLEANEST`` where :func:`auto_cap` is below 1; at least
    ``QUADRIC_MIN_CAP`` stds."""
    cap = auto_cap(relative_noise)
    return (QUADRIC_SHARE if cap >= 1 else QUADRIC_SHARE_CLEANEST), max(cap, QUADRIC_MIN_CAP)


def project_on_normals(before: np.ndarray, after: np.ndarray, k: int = NORMAL_K,
                       num_threads: int = -1) -> np.ndarray:
    """``after`` with every point's move from ``before`` replaced by its component along the
    local normal of ``after`` (PCA of its ``k`` nearest neighbours in ``after``, in the Rust
    core): moves off the surface are kept, slides along it dropped. ``(N, 3)`` float32 in
    and out; N >= k.

    On clean and low-noise clouds the network's tangential moves re-space the points (a
    scan's rows drift together) and raise the error; a surface filter only needs the normal
    component (README "Do no harm")."""
    from ipfn_fast import _core

    before = np.ascontiguousarray(before, dtype=np.float32)
    after = np.ascontiguousarray(after, dtype=np.float32)
    return _core.project_on_normals(before, after, min(int(k), after.shape[0]),
                                    ops._threads(num_threads))


def coherence_revert(before: np.ndarray, after: np.ndarray, k: int = COHERENCE_K,
                     num_threads: int = -1) -> np.ndarray:
    """``after`` with each point's move ``d_i`` from ``before`` shortened by the share of it
    that its neighbours make too: ``after_i - w_i d_i`` with ``w_i = clip(rho_i, 0, 1)``,
    ``rho_i = sum_S <d_j, m_j> / sum_S |d_j|^2`` over ``S`` = i and its ``k`` nearest
    neighbours in ``after``, ``m_j`` the mean move of j's ``k`` neighbours. ``(N, 3)`` in
    (any units, any float dtype) and float64 out; N > k, else a copy of ``after``.

    Why: a filter's move is ``d = e - n`` (n the noise it removes, e the error it leaves).
    Noise is independent from point to point, so the neighbours' mean move is about ``e``,
    and ``<d, e> / |d|^2`` is the share of the move that only adds the error ``e``
    (bias: a smoothed edge, a flattened part), which is also the share that minimises the
    squared error of ``after - w d`` (``|(1 - w) e + w n|^2``). Where the filter only
    removed noise (``e`` small, or ``e`` itself left-over noise, so that ``d`` is its
    high-pass part) ``rho`` is about 0 or negative and nothing changes. The neighbours
    are taken in ``after``, not in the noisy ``before``: there, points whose noise is alike
    are nearer each other, which reads shared noise as a shared move (README "Do no harm":
    neighbours in the input helped more at 0.75-1 % noise and cost up to 11 % at 1.5 %)."""
    after64 = np.asarray(after, dtype=np.float64)
    before64 = np.asarray(before, dtype=np.float64)
    if after64.ndim != 2 or after64.shape[1:] != (3,) or before64.shape != after64.shape:
        raise ValueError(f"before {before64.shape} and after {after64.shape} must both be "
                         f"(N, 3) arrays of the same N")
    n = after64.shape[0]
    k = int(k)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if n <= k:
        return after64.copy()
    # In the Rust core, float64 throughout (the neighbours from its float32 kNN of
    # ``after``): two passes over the points, no (N, k, 3) gathers (cost and memory:
    # benches/bench_coherence.py); a full take-back is exact.
    from ipfn_fast import _core

    return _core.coherence_revert(np.ascontiguousarray(before64), np.ascontiguousarray(after64),
                                  k, ops._threads(num_threads))


def _denoise_unit(network: torch.nn.Module, unit: np.ndarray, *, patch_size: int, seed_k: float,
                  stitching: bool, weight_support: float, device: torch.device,
                  batch_size: int | None, num_threads: int, progress: bool,
                  dtype: torch.dtype, noise: float | None = None) -> np.ndarray:
    """One external iteration on unit-sphere points: ``(N, 3)`` float32 -> ``(N, 3)``;
    ``noise`` (the std in those units) for a noise-conditioned network."""
    plan = plan_patches(unit, patch_size, seed_k, num_threads)
    values = filter_patches(network, unit, plan, batch_size, device, progress,
                            cpu_workers=num_threads if num_threads > 0 else None,
                            autocast_dtype=dtype, noise=noise)
    if stitching:
        weights = patch_weights_for(plan, weight_support, num_threads)
        return stitch_patches(plan, weights, values, unit.shape[0], num_threads)
    union = values.reshape(-1, 3)
    keep = ops.farthest_point_sampling(union, unit.shape[0], start=0, num_threads=num_threads)
    return union[keep]


def _policy_passes(work: np.ndarray, *, network, model, policy: bool, guard, noise,
                   niters: int, normalization: Normalization | None, patch_size: int,
                   seed_k: float, stitching: bool, weight_support: float,
                   device: torch.device, batch_size: int | None, num_threads: int,
                   progress: bool, precision: str, fast: bool,
                   quadric_half: bool = True, side: str | None = None,
                   first_norm: Normalization | None = None,
                   own: bool = False) -> tuple[np.ndarray, float, bool]:
    """``niters`` passes of :func:`denoise` over the finite, non-outlier rows ``work``
    (``(M, 3)`` float64, input units) with one decision of the policy: the noise estimate,
    the weights, the projection and the cap are chosen once, before the first pass.
    ``side`` ("low" or "high", policy only) takes the decisions tied to
    ``AUTO_LOW_NOISE_BELOW`` (the weights, the kurtosis share, the quadric half) as just
    below or at that threshold whatever the level reads (:func:`blend_share`'s two sides);
    the caps still use the level. ``first_norm``: the first pass's normalisation, where the
    caller has it already (else ``normalization`` or the cloud's own). ``own`` (policy
    only): the pass is the ``default`` network's own learnt second pass
    (:data:`OWN_SECOND_PASS`): ``default`` told ``noise`` whatever it reads, without the
    projection, the caps, the quadric half and the coherence step.
    Returns the filtered rows, the noise level the decision used (fraction of the
    network's scale; 0 where no level was needed) and whether the policy's last step
    (:func:`coherence_revert`, below :func:`coherence_below`) applies to this cloud."""
    # The noise std in the units of the points: read once by denoise (or given) wherever
    # the policy or a guard needs it, before the weights are chosen.
    sigma = float(noise) if noise is not None else 0.0
    # ... as a fraction of the radius of the sphere the network sees its patches in.
    first_norm = first_norm or normalization or network_normalization(work,
                                                                      num_threads=num_threads)
    relative = sigma / first_norm.scale if sigma else 0.0
    # The level the low-noise threshold's decisions are taken at (the cloud's own, or one
    # side of the threshold).
    decide = relative
    if policy and side == "low":
        decide = min(relative, float(np.nextafter(AUTO_LOW_NOISE_BELOW, 0.0)))
    elif policy and side == "high":
        decide = max(relative, AUTO_LOW_NOISE_BELOW)
    chosen = DEFAULT_MODEL if model is None else model
    # The policy's choices (weights by level, projection, caps): not for a learnt pass.
    shaped = policy and not own
    if shaped and decide < AUTO_LOW_NOISE_BELOW:
        chosen = LOW_NOISE_MODEL
        network = resolve_model(chosen, fast=fast)
    network = network.to(device)
    net_dtype = resolve_precision(precision, device)
    if isinstance(network, FastIterativePFN) and network.dtype != net_dtype:
        if chosen is None or isinstance(chosen, (str, os.PathLike)):  # cached per precision
            from ipfn_fast.weights import resolve_weights_path

            network = _load_fused(_model_cache_key(resolve_weights_path(chosen)), net_dtype)
            network = network.to(device)
        else:
            network = network.with_precision(net_dtype)

    # Projection onto the normals (policy only) and the cap on every move (input units).
    if shaped:
        project = relative < AUTO_GUARD_BELOW
        max_move = auto_cap(relative) * sigma if project else None
    else:
        project = False
        max_move = None if guard is None or guard == "auto" else float(guard) * sigma
    # Where the policy projects, the cap is shared out per point by the residual of local
    # quadrics (structure_weights); on the first pass of a low-noise cloud also by the
    # shape of wider fits' residuals (kurtosis_weights), and the output is the mean of the
    # network's and the quadrics' capped moves (QUADRIC_SHARE).
    structure = (shaped and project and stitching and relative > 0
                 and work.shape[0] >= NORMAL_K_STRUCTURE)
    quadrics = structure and quadric_half and decide < QUADRIC_BELOW
    revert = shaped and project and stitching and 0 < relative < COHERENCE_BELOW
    if quadrics or revert:  # ... and only as far as the cloud's density allows
        if first_norm.patch_radius:  # measured once for the whole cloud (or a tiled run's)
            patch_radius = first_norm.patch_radius / first_norm.scale
        else:
            patch_radius = median_patch_radius(first_norm.apply(work), DENSITY_PATCH,
                                               num_threads=num_threads)
        quadrics = quadrics and decide < quadric_half_below(patch_radius)
        revert = revert and relative < coherence_below(patch_radius)
    for it in range(int(niters)):
        if normalization is None and it > 0:
            unit, norm = normalize(work, num_threads)
        else:
            norm = first_norm
            unit = norm.apply(work).astype(np.float32)
        step_cap = max_move
        if structure:
            # Where the kurtosis share applies, one kNN serves both fits (the quadrics take
            # its nearest 12 of 24).
            shape_test = (quadric_half and decide < STRUCTURE_KURTOSIS_BELOW
                          and unit.shape[0] >= STRUCTURE_KURTOSIS_K)
            neighbours = (ops.knn(unit, unit, STRUCTURE_KURTOSIS_K, num_threads=num_threads)
                          if shape_test else None)
            fitted, residual = local_quadrics(unit, num_threads, neighbours)
            share = structure_weights(unit, relative * first_norm.scale / norm.scale,
                                      residual=residual)[:, None]
            if shape_test:
                share = share * kurtosis_weights(unit, num_threads, neighbours)[:, None]
            step_cap = max_move * share
        conditioning = None
        if network.config.noise_input:
            # A noise-conditioned network is told the noise of what it filters: the reading
            # on the first pass, the residual's on later ones (read as _repeat_test reads it).
            conditioning = relative * first_norm.scale / norm.scale
            if it > 0:
                conditioning = _residual_noise(unit, num_threads)
        filtered = _denoise_unit(network, unit, patch_size=int(patch_size), seed_k=seed_k,
                                 stitching=stitching, weight_support=float(weight_support),
                                 device=device, batch_size=batch_size,
                                 num_threads=num_threads, progress=progress, dtype=net_dtype,
                                 noise=conditioning)
        if project and stitching:
            filtered = project_on_normals(unit, filtered, num_threads=num_threads)
        moved = norm.restore(filtered)
        moved = moved if step_cap is None else cap_displacement(work, moved, step_cap)
        if quadrics:  # (the farthest move is then auto_bound(relative) stds)
            weight, stds = _quadric_half(relative)
            smoothed = cap_displacement(work, norm.restore(fitted), stds * sigma * share)
            moved = (1.0 - weight) * moved + weight * smoothed
        work = moved

    return work, relative, revert


@functools.lru_cache(maxsize=8)
def _learnt_second_pass(key: tuple[str, float]) -> bool:
    """Whether the weights at ``key`` (:func:`_model_cache_key`) were trained with
    ``self_pass`` (their JSON's training config)."""
    from ipfn_fast.weights import read_model_info

    config = read_model_info(key[0]).get("training", {}).get("train_config") or {}
    return float(config.get("self_pass") or 0.0) > 0.0


def own_second_pass() -> bool:
    """Whether ``niters="auto"``'s second pass after a first pass of ``default`` is the
    network's own (:data:`OWN_SECOND_PASS`)."""
    if OWN_SECOND_PASS != "auto":
        return bool(OWN_SECOND_PASS)
    from ipfn_fast.weights import resolve_weights_path

    return _learnt_second_pass(_model_cache_key(resolve_weights_path(DEFAULT_MODEL)))


def _residual_noise(points: np.ndarray, num_threads: int,
                    cloud_scale: float | None = None) -> float:
    """The noise std left in a filtered output ``(M, 3)``, in its units: the estimate
    without the structure tests (a filtered output is smooth: they would read it as clean),
    on ``RESIDUAL_QUERIES`` queries. ``cloud_scale``: for a piece of a larger cloud (a
    training patch), that cloud's unit-sphere radius, so that the estimate's balls are the
    size they would be on the whole cloud."""
    from ipfn_fast.noise import BALL_RADIUS, estimate_noise

    scale = unit_sphere(points).scale
    radius = BALL_RADIUS * (cloud_scale / scale if cloud_scale else 1.0)
    return float(estimate_noise(points, radius=radius, num_queries=RESIDUAL_QUERIES,
                                num_threads=num_threads, structure_tests=False) * scale)


def _repeat_test(work: np.ndarray, level: float, normalization: Normalization | None,
                 num_threads: int) -> tuple[float, Normalization] | None:
    """``niters="auto"``'s test after a pass of the policy: the output ``work`` (``(M, 3)``
    float64, input units) of a pass that used noise ``level`` (fraction of the network's
    scale) gets another where its residual noise reads between ``AUTO_REPEAT_ABOVE`` and
    ``AUTO_REPEAT_BELOW``, below ``AUTO_REPEAT_SHARE`` times ``level``, and ``level`` was
    below ``AUTO_REPEAT_INPUT_BELOW``. Returns ``(residual std in input units, the
    normalisation of that pass)``, or None for no pass."""
    if not level < AUTO_REPEAT_INPUT_BELOW:
        return None
    # The residual in input units, and relative to the scale the network sees.
    residual = _residual_noise(work, num_threads)
    norm = normalization or network_normalization(work, num_threads=num_threads)
    relative = residual / norm.scale
    if AUTO_REPEAT_ABOVE < relative < AUTO_REPEAT_BELOW and relative < AUTO_REPEAT_SHARE * level:
        return residual, norm
    return None


def denoise(points: Any, model: Any = None, *, patch_size: int = 1000, seed_k: float = DEFAULT_SEED_K,
            niters: int | str = "auto", stitching: bool = True, device: str | torch.device | None = None,
            batch_size: int | None = None, num_threads: int = -1, progress: bool = False,
            nan_policy: str = "raise", weight_support: float = PAPER_SUPPORT,
            fast: bool = True, precision: str = "auto", outliers: Any = None,
            return_mask: bool = False, guard: float | str | None = "auto",
            noise: float | None = None, normalization: Normalization | None = None):
    """Denoise a point cloud with IterativePFN and generalized patch stitching.

    The cloud is normalised to the unit sphere (in float64), covered by
    ``R = floor(seed_k N / P)`` FPS patches of the ``P`` nearest neighbours of each seed
    (plus extra patches for any point no patch reaches), every patch is filtered by the
    network centred on its seed, and each point takes its filtered position from the patch
    where its Gaussian weight ``exp(-d^2 / (weight_support * r)^2)`` is largest
    (d = distance to the seed, r = patch radius). The result is mapped back to the input's
    coordinates in float64.

    Args:
        points: ``(N, 3)`` numpy array or torch tensor, any real dtype, any units; or an
            ``open3d.geometry.PointCloud`` / ``trimesh.PointCloud`` (see
            :mod:`ipfn_fast.interop`: colours are carried, Open3D normals are dropped).
        model: None (the shipped "default" weights), a shipped-weights name, a path to
            ``X.safetensors``, an :class:`IterativePFN` (never modified or moved; it is run
            as in eval mode, with its BatchNorm running statistics), or a
            :class:`~ipfn_fast.nn.fast.FastIterativePFN`.
        patch_size: P, points per patch (1000 in the paper, 100 for Kinect scans). Clouds of
            at most P points are one patch.
        seed_k: patch oversampling factor: every point lies in about ``seed_k`` patches
            (default 4; the paper's 6 costs 1.5x the time for a 0.3-0.9 % lower mean CD on
            the development split, README "Speed against quality").
        niters: external iterations. An integer n: the whole pipeline n times on its own
            output, with one decision of the policy (noise, weights, cap). ``"auto"``
            (default): with the default policy (``guard="auto"``, shipped weights) the
            output's noise is estimated after the first pass, and where it still reads
            between ``AUTO_REPEAT_ABOVE`` and ``AUTO_REPEAT_BELOW`` (0.4-1.6 % of the
            radius) the whole policy runs again on the output, deciding anew from that
            residual (``AUTO_MAX_PASSES`` = 2), provided the input read below
            ``AUTO_REPEAT_INPUT_BELOW`` (3 %, the top of the training noise) and the
            residual reads below the input's level (``AUTO_REPEAT_SHARE``: more is
            structure, not noise left over); otherwise one pass. Measured on the validation meshes (README "External
            iterations"): clean or lightly noisy outputs stop after one pass, 2-2.5 %
            noise at 30K-50K points gets 30-45 % lower CD from the second.
        stitching: False = the paper's ablation: filter all patches, then FPS-downsample the
            union of all outputs back to N points. Row i is then *not* point i.
        device: where the network runs; None = CUDA when available, else the CPU. Patching
            and stitching always run on the CPU (Rust core).
        batch_size: patches per network call (bounds memory); None = 8 on CPU, 32 on CUDA.
        num_threads: threads for the Rust core and the network; -1 = all cores (the
            calling thread's torch setting). On the CPU the network runs that many batches
            side by side in threads of its own, one torch thread each (see
            :func:`filter_patches`); no thread setting of the caller or of the process is
            changed, and the result does not depend on it.
        progress: show a tqdm bar over patches.
        nan_policy: "raise" (ValueError for non-finite rows) or "keep" (pass them through
            untouched and filter only the finite rows).
        weight_support: ``r_s / r``; 1/3 in the paper's text, 1.0 in the published code
            (the argmax can differ near patch borders).
        fast: run the fused inference network (exact algebra; False = the plain module).
        precision: "float32"; "bfloat16" (the network's matmuls in bf16, on AMX /
            AVX512-BF16 CPUs and tensor-core GPUs; its first layer, the kNN distances,
            the residual updates, the normalisation and the output stay float32/float64);
            "auto" = bfloat16 where the hardware computes it natively
            (:func:`ipfn_fast.nn.precision.bf16_supported`), else float32.
        outliers: None, or outlier removal before smoothing (so that outliers never drag a
            patch): a spec (``"statistical"``, ``"statistical:K,STD"``, ``"radius:R,MIN"``,
            R in the units of the points, or a dict of :func:`ipfn_fast.remove_outliers`
            keywords), run once on the finite rows with Open3D's exact semantics, or an
            ``(N,)`` bool mask, True = inlier. Outliers are left out of every iteration
            and returned *unchanged* (row alignment is kept; drop them with the mask).
        return_mask: also return the ``(N,)`` bool numpy mask of the rows that were smoothed
            (finite and not an outlier).
        guard: the do-no-harm policy. ``"auto"`` (default): with the shipped weights
            (``model`` None) the cloud's noise std is estimated once
            (:func:`ipfn_fast.noise.estimate_noise`, or ``noise``); below
            ``AUTO_LOW_NOISE_BELOW`` (0.75 % of the unit-sphere radius) the shipped
            ``lownoise`` weights filter it (and between the edges of ``AUTO_BLEND_BAND``
            the policy runs on both sides of that threshold and blends the two outputs,
            :func:`blend_share`), and below ``AUTO_GUARD_BELOW`` (1.5 %) every move
            is projected onto the output's local normal (:func:`project_on_normals`) and
            capped at :func:`auto_cap` times the std (0.5 at 0.1 % noise and below, 2 at
            0.8 % and above), times each point's :func:`structure_weights` (no move where
            a quadric over its 12 neighbours leaves 4 stds or more) and, below
            ``STRUCTURE_KURTOSIS_BELOW`` (0.75 %), its :func:`kurtosis_weights` (no move
            where quadrics over 24 neighbours leave residuals of kurtosis 1.8 or less on
            average: two sheets or facets rather than noise), and averaged with the
            move onto that quadric (:func:`local_quadrics`, ``QUADRIC_SHARE``, capped at
            no less than 1.5 stds times the same share); after the last pass, each move
            is shortened by the share of it that its neighbours make too
            (:func:`coherence_revert`: bias, such as smoothed edges and flattened parts,
            rather than removed noise), below :func:`coherence_below` (1.5 %, less for
            dense clouds); noisier clouds get the network's output as is. With any other ``model``, "auto" is no guard. A
            number c > 0: no point moves farther than c times the estimated std (no
            projection, any model). None: the network's output as is. Measured on the
            development split (README "Do no harm"): at noise 0 the mean move is at most
            0.011 % of the radius, at 0.25 % noise the mean CD is 0.85x the input's
            (Poisson-disk; guard off: 2.7-4.2x).
        noise: the cloud's noise std in the units of the points (e.g. a sensor's
            specification), instead of the estimate, for ``guard`` and for a
            noise-conditioned network (``config.noise_input``, which is told the noise of
            each pass; without ``noise`` the estimate is read for it). A tiled run
            (:func:`ipfn_fast.denoise_file`) passes one estimate for the whole cloud, so that
            neither the cap nor the choice of weights depends on the tiling.
        normalization: None (each iteration normalises the cloud by
            :func:`ipfn_fast.geometry.network_normalization`: its unit sphere, or for a
            cloud denser than any of training the scale at which its median patch has
            radius ``MIN_PATCH_RADIUS``), or the :class:`Normalization` to use instead: a
            tile of a larger cloud passes the scale of the whole cloud, so that the network
            sees its patches as in an untiled run (:func:`ipfn_fast.denoise_file`).

    Returns:
        Same type (numpy / torch, same device; Open3D / trimesh point cloud), dtype and
        shape as ``points``; with ``stitching=True`` row i is filtered point i. Outliers and
        non-finite rows keep their input coordinates. With ``return_mask=True`` a pair
        ``(result, smoothed_mask)``. The input is never modified.

    Raises:
        ValueError: bad shapes or arguments, non-finite rows with ``nan_policy="raise"``,
            fewer than ``k + 1`` (finite) points, or all points identical.
    """
    if guard is not None and guard != "auto" and not (
            isinstance(guard, (int, float, np.integer, np.floating))
            and not isinstance(guard, bool) and math.isfinite(guard) and guard > 0):
        raise ValueError(f"guard must be 'auto', None or a positive number, got {guard!r}")
    if noise is not None and not (isinstance(noise, (int, float, np.integer, np.floating))
                                  and not isinstance(noise, bool) and math.isfinite(noise)
                                  and noise > 0):
        raise ValueError(f"noise must be None or a positive number, got {noise!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(map(repr, PRECISIONS))}, "
                         f"got {precision!r}")
    if nan_policy not in ("raise", "keep"):
        raise ValueError(f"nan_policy must be 'raise' or 'keep', got {nan_policy!r}")
    if niters != "auto" and (isinstance(niters, bool) or not isinstance(niters, (int, np.integer))
                             or niters < 1):
        raise ValueError(f"niters must be 'auto' or an integer >= 1, got {niters!r}")
    if not (isinstance(seed_k, (int, float, np.integer, np.floating)) and seed_k > 0):
        raise ValueError(f"seed_k must be a positive number, got {seed_k!r}")
    if not (isinstance(weight_support, (int, float)) and math.isfinite(weight_support)
            and weight_support > 0):
        raise ValueError(f"weight_support must be a positive number, got {weight_support!r}")
    if batch_size is not None and (not isinstance(batch_size, (int, np.integer)) or batch_size < 1):
        raise ValueError(f"batch_size must be None or an integer >= 1, got {batch_size!r}")
    if normalization is not None and not isinstance(normalization, Normalization):
        raise ValueError(f"normalization must be None or a Normalization, got "
                         f"{type(normalization).__name__}")
    if not isinstance(return_mask, bool):
        raise ValueError(f"return_mask must be True or False, got {return_mask!r}")  # noqa: TRY004 - every bad argument is a ValueError
    foreign = foreign_cloud(points)
    pts64, kind, dtype = ((foreign.points, "foreign", None) if foreign is not None
                          else _as_numpy64(points))
    if pts64.ndim != 2 or pts64.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts64.shape}")
    network = resolve_model(model, fast=fast)
    if noise is not None and guard is None and not network.config.noise_input:
        raise ValueError("noise is the guard's reference (or a noise-conditioned network's "
                         "input): pass guard='auto' or guard=c")
    k = network.config.k
    if not isinstance(patch_size, (int, np.integer)) or patch_size < k + 1:
        raise ValueError(f"patch_size must be an integer >= k + 1 = {k + 1} (the model's graphs "
                         f"use k = {k} neighbours), got {patch_size!r}")
    finite = np.isfinite(pts64).all(axis=1)
    num_bad = int((~finite).sum())
    if num_bad and nan_policy == "raise":
        raise ValueError(f"points has {num_bad} rows with NaN or Inf; clean them or pass "
                         f"nan_policy='keep' to pass them through unfiltered")
    # Outliers go before smoothing so that they never drag a patch; like non-finite rows
    # they come back unchanged.
    keep = keep_mask(outliers, pts64, finite, num_threads)
    work = pts64[keep] if num_bad or outliers is not None else pts64
    if work.shape[0] < k + 1:
        raise ValueError(f"points must have at least k + 1 = {k + 1} finite points for the "
                         f"model's {k}-neighbour graphs, got {work.shape[0]}")
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    # Never move the caller's module: copy it when it lives elsewhere.
    tensors = [*network.parameters(), *network.buffers()]
    if network is model and any(t.device != device for t in tensors):
        network = copy.deepcopy(network)
    policy = guard == "auto" and model is None
    run = functools.partial(
        _policy_passes, network=network, model=model, policy=policy, guard=guard,
        normalization=normalization, patch_size=int(patch_size), seed_k=seed_k,
        stitching=stitching, weight_support=float(weight_support), device=device,
        batch_size=batch_size, num_threads=num_threads, progress=progress,
        precision=precision, fast=fast)
    # The noise level first, once, for the policy (it also decides whether both sides of
    # the low-noise threshold run), for a cap of guard=c and for a noise-conditioned network.
    if noise is None and (policy or guard not in (None, "auto") or network.config.noise_input):
        from ipfn_fast.noise import estimate_noise

        noise = estimate_noise(work) * unit_sphere(work).scale
    first_norm, share = None, 1.0
    if policy:
        first_norm = normalization or network_normalization(work, num_threads=num_threads)
        share = blend_share(noise / first_norm.scale)

    def passes(side: str | None) -> np.ndarray:
        out = work
        if niters != "auto":
            out, _, revert = run(out, noise=noise, niters=int(niters), side=side,
                                 first_norm=first_norm)
        else:
            # The whole policy again on its own output while the output still reads noisy:
            # the second pass re-estimates the (residual) noise, so it picks its own weights
            # and cap, and a clean output is left alone (README "External iterations").
            out, level, revert = run(out, noise=noise, niters=1, side=side,
                                     first_norm=first_norm)
            # (a learnt second pass follows a first pass of default: the high side's)
            own = policy and side == "high" and own_second_pass()
            for _ in range(AUTO_MAX_PASSES - 1):
                repeat = (_repeat_test(out, level, normalization, num_threads)
                          if policy and stitching else None)
                if repeat is None:
                    break
                residual, norm = repeat
                # The pass sees the output at the scale just measured (computed once).
                out, level, _ = run(out, noise=residual, niters=1, normalization=norm,
                                    quadric_half=False, own=own)
        if revert:  # decided by the first pass, applied to the moves of all of them
            out = coherence_revert(work, out, num_threads=num_threads)
        return out

    if not policy:
        work = passes(None)
    elif share <= 0.0:  # (outside the band the side is the one the level reads on)
        work = passes("low")
    elif share >= 1.0:
        work = passes("high")
    else:  # in AUTO_BLEND_BAND: both sides, row by row (the same input rows)
        work = (1.0 - share) * passes("low") + share * passes("high")

    result = pts64.copy()
    result[keep] = work
    if kind == "torch":
        out = torch.from_numpy(result).to(device=points.device, dtype=dtype)
    elif kind == "foreign":
        out = foreign.rebuild(result)
    else:
        out = result.astype(dtype, copy=False)
    return (out, keep) if return_mask else out
