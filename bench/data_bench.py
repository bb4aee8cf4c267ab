"""SemanticKITTI data benchmark: synthetic generator, sample loading, label pyramid, real-scan voxelization.

    python bench/data_bench.py                      # 2 sequences x 10 scans, into a temporary folder
    python bench/data_bench.py --frames 20 --json out.json

Reported: wall time of ``synth.write_dataset`` for the dataset (cold: includes JAX compilation, as a user sees
it), the warm time of one scan's ray casting (64 x azimuths rays against the scene, median of repeats), the time
of ``data.load_sample`` and of ``data.augment`` per sample (median over the train frames), of
``kitti.label_pyramid`` on a full 256 x 256 x 32 label, and, when the real sample is found, the IoU of
``voxelize_points`` against each real ``voxels/*.bin`` (grid origin z = -2.2 m, the sample's v1.0 shift).
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from omega_jax.geometry import raycast
from omega_jax.runtime import machine
from omega_jax.ssc import data, kitti, synth


@dataclasses.dataclass(frozen=True)
class Args:
    sequences: int = 2
    frames: int = 10
    azimuths: int = 2048
    repeats: int = 5
    mini: Path = Path(os.environ.get("OMEGA_KITTI_MINI", Path(__file__).resolve().parents[2] / "shared/data/semantickitti_mini"))
    """real SemanticKITTI sample (skipped when absent)"""
    json: Path | None = None


def _median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)




def main(args: Args) -> dict:
    label_config = kitti.load_label_config()
    lidar = dataclasses.replace(synth.LidarConfig(), azimuths=args.azimuths)
    config = synth.SynthConfig(sequences=args.sequences, frames=args.frames, lidar=lidar)
    results = machine.machine_info()
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        synth.write_dataset(tmp, config)
        results["generate_s"] = time.perf_counter() - start

        scene = synth.make_scene(np.random.default_rng(0), length=60.0, ground=-lidar.height)
        scan = jax.jit(raycast.scan, static_argnums=0)
        cast = lambda: jax.block_until_ready(scan(lidar.sensor(), scene, jnp.zeros(3), jnp.eye(3)))  # noqa: E731
        cast()
        results["cast_rays_s"] = _median_seconds(cast, args.repeats)
        results["rays"] = int(lidar.beams * lidar.azimuths)
        results["primitives"] = int(sum(prims.count for _, prims in scene.groups()))

        frames = data.index_split(tmp, "train", label_config)
        results["load_sample_s"] = statistics.median(
            _median_seconds(lambda f=f: data.load_sample(f, label_config), 1) for f in frames
        )
        sample = data.load_sample(frames[0], label_config)
        rng = np.random.default_rng(0)
        results["augment_s"] = _median_seconds(lambda: data.augment(sample, rng), args.repeats)
        results["label_pyramid_s"] = _median_seconds(lambda: kitti.label_pyramid(sample["label"]), args.repeats)

    seq = args.mini / "sequences/08"
    if seq.is_dir():
        results["real_iou"] = {}
        for frame in ("000000", "000005", "001000"):
            points = kitti.read_scan(seq / "velodyne" / f"{frame}.bin")
            target = kitti.read_voxel_mask(seq / "voxels" / f"{frame}.bin")
            for z_min in (-2.2, -2.0):
                ours = data.voxelize_points(points, origin=(0.0, -25.6, z_min))
                results["real_iou"][f"{frame}@{z_min}"] = float((ours & target).sum() / (ours | target).sum())
    for key, value in results.items():
        print(f"{key:16s} {value:.4g}" if isinstance(value, float) else f"{key:16s} {value}")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main(tyro.cli(Args))
