"""Where a filter's Chamfer distance comes from: off the surface, or along it.

    python scripts/eval_error_parts.py                                  # shipped defaults
    python scripts/eval_error_parts.py --weights W                      # W alone, no policy
    python scripts/eval_error_parts.py --default-weights W --noise 0.01,0.02,0.025
    python scripts/eval_error_parts.py --methods jet --jet-k 24

The protocol's clouds (``ipfn_fast.evaluate.evaluation_clouds``: the 6 evaluation meshes,
Poisson-disk, 10K points by default). For every filtered cloud, all x 1e5 in the clean
cloud's unit sphere (squared distances, as the protocol's CD):

- ``CD``: the protocol's Chamfer distance to the clean cloud;
- ``off``: the mean squared distance of the filtered points to the mesh (the first half
  of P2M, exact point-triangle distances): the noise the filter left across the surface;
- ``along``: the CD of the filtered points once each is moved onto its nearest surface
  point: what is left when ``off`` is removed, i.e. how the points lie along the surface;
- ``oracle``: ``along`` of the noisy input (every noisy point moved onto its nearest
  surface point): what a filter that removes exactly the noise across the surface, and
  nothing else, would score.

The nearest surface point is read off a dense uniform sample of the mesh (``--dense``
points, 3M by default; read that way, the squared distance to the mesh is within 0.1 x 1e-5
of the exact one on these meshes: ``docs/results/error_parts_v016.txt``).
``CD - along`` is what the filter loses across the surface, ``along - oracle`` what it
loses along it. The last row of each setting also leaves out ``cycloidal``, whose 10K
samples do not resolve its parts (the model card's "Do no harm").
"""

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHAPES = "fertility,m355,cycloidal,chair_model,ADIS16480,busted"
UNRESOLVED = "cycloidal"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", default=str(ROOT.parent / "shared/data/meshes"))
    parser.add_argument("--shapes", default=SHAPES,
                        help="comma-separated mesh stems, or train / all (as eval_guard.py)")
    parser.add_argument("--resolution", type=int, default=10000)
    parser.add_argument("--noise", default="0.01,0.02", help="Gaussian stds, share of radius")
    parser.add_argument("--methods", default="ipfn", help="ipfn and/or jet")
    parser.add_argument("--jet-k", type=int, default=24)
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--weights", default=None, help="weights scored alone (no policy)")
    group.add_argument("--default-weights", default=None,
                       help="the default policy with these weights as `default`")
    parser.add_argument("--dense", type=int, default=3_000_000,
                        help="points of the uniform mesh sample the projection reads")
    args = parser.parse_args()

    from eval_guard import select_meshes  # this folder: run as a script
    from ipfn_fast import _core
    from ipfn_fast.evaluate import evaluation_clouds, ipfn_method, jet_method, parse_noise_specs
    from ipfn_fast.metrics import chamfer_distance, point_to_mesh_pointwise
    from ipfn_fast.sampling import sample_surface

    meshes = select_meshes(Path(args.meshes), args.shapes)
    try:
        specs = parse_noise_specs([f"gaussian:{s}" for s in args.noise.split(",") if s])
    except ValueError as error:
        raise SystemExit(f"error: --noise: {error}") from None
    methods = {}
    for name in [m for m in args.methods.split(",") if m]:
        if name == "ipfn":
            methods["ipfn"] = ipfn_method(args.weights, args.default_weights)
        elif name == "jet":
            methods[f"jet k={args.jet_k}"] = jet_method(args.jet_k)
        else:
            raise SystemExit(f"error: --methods: unknown method {name!r} (ipfn, jet)")

    rows: dict[tuple[str, str], list[tuple[str, float, float, float, float]]] = {}
    dense_of: dict[str, tuple[np.ndarray, object]] = {}
    for cloud in evaluation_clouds(meshes, [args.resolution], specs):
        if cloud.shape not in dense_of:  # one mesh at a time: the sample is 72 MB
            dense = sample_surface(cloud.vertices, cloud.faces, args.dense, "uniform", seed=[1])
            dense_of = {cloud.shape: (dense, _core.KDTree(dense.astype(np.float32)))}
        dense, tree = dense_of[cloud.shape]
        scale = 1e5 / cloud.radius**2  # x 1e5 in the clean cloud's unit sphere

        def onto_surface(points: np.ndarray, dense=dense, tree=tree) -> np.ndarray:
            index, _ = tree.nearest(np.ascontiguousarray(points, dtype=np.float32))
            return dense[index]

        oracle = chamfer_distance(onto_surface(cloud.noisy), cloud.clean) * 1e5
        for name, method in methods.items():
            out = method(cloud.noisy)
            cd = chamfer_distance(out, cloud.clean) * 1e5
            off = point_to_mesh_pointwise(out, cloud.vertices, cloud.faces,
                                          normalize=False).mean() * scale
            along = chamfer_distance(onto_surface(out), cloud.clean) * 1e5
            rows.setdefault((name, cloud.label), []).append((cloud.shape, cd, off, along,
                                                             oracle))
            print(f"{cloud.shape:>12} {cloud.label:<18} {name:<9} CD {cd:7.2f}  off {off:6.2f}"
                  f"  along {along:7.2f}  oracle {oracle:7.2f}", file=sys.stderr, flush=True)

    print("| method | setting | shapes | CD | off | along | oracle | CD - along | along - oracle |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (name, label), values in rows.items():
        for subset, kept in (("all", values),
                             (f"without {UNRESOLVED}", [v for v in values if v[0] != UNRESOLVED])):
            if not kept or (subset != "all" and len(kept) == len(values)):
                continue
            cd, off, along, oracle = np.mean([v[1:] for v in kept], axis=0)
            print(f"| {name} | {label} | {subset} ({len(kept)}) | {cd:.2f} | {off:.2f} | "
                  f"{along:.2f} | {oracle:.2f} | {cd - along:.2f} | {along - oracle:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
