"""Do relsim's CPU and CUDA paths agree? Simulates the same scenes on both and prints the differences.

python benchmarks/relsim_cuda_check.py [--scenes 64]
"""

from __future__ import annotations

import argparse

import numpy as np

from relsim import ActionConfig, PhysicsConfig, SceneConfig, sample_scene
from relsim.physics import PairSimulator


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scenes", type=int, default=64)
    parser.add_argument("--device", default="cuda:0")
    args = parser.parse_args()
    scenes = [sample_scene(i, seed=4, scene=SceneConfig(placement="near"), actions=ActionConfig()) for i in range(args.scenes)]
    physics = PhysicsConfig()
    cpu = PairSimulator(physics, device="cpu").simulate(scenes)
    gpu = PairSimulator(physics, device=args.device).simulate(scenes)
    differences, contact_differences, agree = [], [], []
    for scene_cpu, scene_gpu in zip(cpu, gpu, strict=True):
        for a, b in zip(scene_cpu, scene_gpu, strict=True):
            difference = float(np.linalg.norm(a.delta_position - b.delta_position))
            differences.append(difference)
            if a.contact or b.contact:
                contact_differences.append(difference)
            agree.append(a.contact == b.contact)
    print(f"\nCPU vs {args.device} on {args.scenes} near-placement scenes ({len(differences)} actions):")
    print(f"  |dp| difference: median {np.median(differences) * 1e3:.4f} mm, max {np.max(differences) * 1e3:.3f} mm")
    if contact_differences:
        print(
            f"  on contact actions ({len(contact_differences)}): median {np.median(contact_differences) * 1e3:.3f} mm, "
            f"p90 {np.percentile(contact_differences, 90) * 1e3:.3f} mm"
        )
    print(f"  contact flags agree on {100 * np.mean(agree):.1f} % of actions")


if __name__ == "__main__":
    main()
