#!/usr/bin/env python3
"""Gymnasium's step rate for the MuJoCo tasks, for `cargo xtask bench --torch`: the same
loop as `cobimo bench`'s env_steps_per_s (100k steps of the same action pattern, a reset
whenever an episode ends), through Gymnasium's v4 classes on MuJoCo 3.17's Python bindings.
Figures are named "gym/env_steps_per_s/<task>"; --out FILE writes them."""

import argparse
import json
import time

import gymnasium as gym
import numpy as np

TASKS = {"hopper": "Hopper-v4", "walker2d": "Walker2d-v4", "halfcheetah": "HalfCheetah-v4"}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--only")
    ap.add_argument("--out")
    ap.add_argument("--steps", type=int, default=100_000)
    args = ap.parse_args()
    figs = []
    for task, gym_id in TASKS.items():
        name = f"env_steps_per_s/{task}"
        if args.only and args.only not in name:
            continue
        env = gym.make(gym_id)
        dim = env.action_space.shape[0]
        env.reset(seed=0)
        pattern = [np.full(dim, ((i % 7) - 3) / 3.0) for i in range(7)]

        def work():
            for i in range(args.steps):
                _, _, terminated, truncated, _ = env.step(pattern[i % 7])
                if terminated or truncated:
                    env.reset()

        work()
        rates = []
        for _ in range(max(1, args.repeats)):
            t = time.perf_counter()
            work()
            rates.append(args.steps / (time.perf_counter() - t))
        rates.sort()
        med = rates[len(rates) // 2]
        fig = {"name": "gym/" + name, "value": med, "unit": "steps/s", "median": med,
               "min": rates[0], "max": rates[-1], "repeats": len(rates)}
        print(f"{fig['name']:<42} {med:>12.1f} steps/s          "
              f"(min {rates[0]:.1f}, max {rates[-1]:.1f}, {len(rates)} repeats)", flush=True)
        figs.append(fig)
        if args.out:
            with open(args.out, "w") as f:
                json.dump(figs, f, indent=2)


if __name__ == "__main__":
    main()
