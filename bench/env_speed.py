"""Env steps per second against the bare JSBSim bound, measured in the same process.

The bound is two FDMs stepping run() for the same number of frames as the env: once with the
stock bundled f16 and once with the project's model (the f16 plus its native control laws).
The ratios say how much of the env's time is JSBSim itself.
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import jsbsim
import numpy as np

import aircraft
from aircraft.f16 import F16, InitialCondition


def _bare_seconds(fdms: list, frames: int) -> float:
    start = time.perf_counter()
    for fdm in fdms:
        run = fdm.run
        for _ in range(frames):
            run()
    return time.perf_counter() - start


def _stock_fdms(sim_hz: int) -> list:
    fdms = []
    for _ in range(2):
        fdm = jsbsim.FGFDMExec(jsbsim.get_default_root_dir())
        fdm.set_debug_level(0)
        fdm.load_model("f16")
        fdm.set_dt(1.0 / sim_hz)
        fdm["ic/h-sl-ft"], fdm["ic/vt-fps"] = 15_000.0, 600.0
        fdm.run_ic()
        fdm["propulsion/set-running"] = -1
        fdm["simulation/do_simple_trim"] = 1
        fdms.append(fdm)
    return fdms


def _project_fdms(sim_hz: int) -> list:
    planes = [F16(sim_hz) for _ in range(2)]
    for plane in planes:
        plane.reset(InitialCondition())
    return [plane.fdm for plane in planes]


def _env_seconds(env, steps: int, rng: np.random.Generator) -> float:
    env.reset(seed=0)
    actions = rng.uniform(-0.1, 0.1, size=(steps, 2)).astype(np.float32)
    start = time.perf_counter()
    for i in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[i])
        if terminated or truncated:
            env.reset()
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="agent steps per repeat")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many repeats")
    args = parser.parse_args(argv)
    env = gymnasium.make(aircraft.ENV_ID)
    cfg = env.unwrapped.config
    frames = args.steps * cfg.substeps
    stock, project = _stock_fdms(cfg.sim_hz), _project_fdms(cfg.sim_hz)
    rng = np.random.default_rng(0)
    t_env = min(_env_seconds(env, args.steps, rng) for _ in range(args.repeats))
    t_stock = min(_bare_seconds(stock, frames) for _ in range(args.repeats))
    t_project = min(_bare_seconds(project, frames) for _ in range(args.repeats))
    print(f"agent steps: {args.steps} x {cfg.substeps} frames x 2 aircraft, best of {args.repeats}")
    print(f"env (gymnasium.make)       : {args.steps / t_env:8.0f} steps/s")
    print(
        f"bare JSBSim, project model : {args.steps / t_project:8.0f} steps/s  ratio {t_project / t_env:.3f}"
    )
    print(
        f"bare JSBSim, stock f16     : {args.steps / t_stock:8.0f} steps/s  ratio {t_stock / t_env:.3f}"
    )


if __name__ == "__main__":
    main()
