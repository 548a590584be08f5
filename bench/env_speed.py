"""Env steps per second against the bare JSBSim bound, measured in the same process.

The bound is two FDMs stepping run() for the same number of frames as the env: once with the
stock bundled f16, and once with the env's own FDMs as it flies them (the f16 plus the native
control laws, the lead in attitude hold).
The ratios say how much of the env's time is JSBSim itself. The env is flown by the teacher
(whole episodes, as training does); its actions are computed outside the timed calls, and
resets are timed apart and then charged once per full episode.
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import jsbsim
import numpy as np

import aircraft
from aircraft.teacher import Teacher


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


def _project_fdms() -> list:
    """The env's own two FDMs, configured as the env flies them (the lead in attitude hold)."""
    env = aircraft.TrailEnv()
    env.reset(seed=0)
    env.lead.set_attitude_targets(0.0, 0.0)
    env.chase.set_rate_targets(1.0, 0.0)
    return [env.lead.fdm, env.chase.fdm]


def _env_seconds(env, steps: int) -> tuple[float, list[float]]:
    """Seconds inside env.step over `steps` teacher-flown steps, and each reset's seconds."""
    teacher = Teacher(env.unwrapped.config)
    _, info = env.reset(seed=0)
    stepping, resets = 0.0, []
    for i in range(steps):
        action = teacher.act(info)  # outside the timing: the policy is not the env
        start = time.perf_counter()
        _, _, terminated, truncated, info = env.step(action)
        stepping += time.perf_counter() - start
        if terminated or truncated:
            start = time.perf_counter()
            _, info = env.reset(seed=i)
            resets.append(time.perf_counter() - start)
    return stepping, resets


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="agent steps per repeat")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many repeats")
    args = parser.parse_args(argv)
    env = gymnasium.make(aircraft.ENV_ID)
    cfg = env.unwrapped.config
    frames = args.steps * cfg.substeps
    stock, project = _stock_fdms(cfg.sim_hz), _project_fdms()
    runs = [_env_seconds(env, args.steps) for _ in range(args.repeats)]
    t_env = min(r[0] for r in runs)
    resets = [t for r in runs for t in r[1]] or [_time_reset(env) for _ in range(args.repeats)]
    t_reset = float(np.median(resets))
    t_stock = min(_bare_seconds(stock, frames) for _ in range(args.repeats))
    t_project = min(_bare_seconds(project, frames) for _ in range(args.repeats))
    # One reset per full episode, spread over its steps.
    t_episode = t_env + t_reset * args.steps / cfg.max_steps
    print(
        f"agent steps: {args.steps} x {cfg.substeps} frames x 2 aircraft, teacher-flown, "
        f"best of {args.repeats}"
    )
    print(f"env.step (gymnasium.make)      : {args.steps / t_env:8.0f} steps/s")
    print(
        f"  with a reset every episode   : {args.steps / t_episode:8.0f} steps/s "
        f"(reset {1e3 * t_reset:.1f} ms)"
    )
    print(
        f"bare JSBSim, project model     : {args.steps / t_project:8.0f} steps/s  "
        f"ratio {t_project / t_env:.3f} (with resets {t_project / t_episode:.3f})"
    )
    print(
        f"bare JSBSim, stock f16         : {args.steps / t_stock:8.0f} steps/s  "
        f"ratio {t_stock / t_env:.3f} (with resets {t_stock / t_episode:.3f})"
    )


def _time_reset(env) -> float:
    start = time.perf_counter()
    env.reset(seed=1)
    return time.perf_counter() - start


if __name__ == "__main__":
    main()
