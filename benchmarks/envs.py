"""Environment throughput: physics steps/s and rendered frames/s of the MJX tasks.

For each task and batch size B it times, with compile excluded (reported separately) and
`block_until_ready` around each repeat:

* physics: `K` control steps of the vmapped MJX physics alone (each control step is
  `n_substeps` `mjx.step` calls), reported as control steps/s and physics steps/s;
* render: rendering the task's egocentric/fixed camera for B states, frames/s;
* env: the full `env.step` (physics + observation rendering), env steps/s = frames/s.

Usage (CPU here, GPU through the device tool):

    python -m benchmarks.envs --tasks nav push --batch 1 64 1024 4096 --out benchmarks/envs.json
"""

from __future__ import annotations

import argparse
import os
import platform

from wmplan import runtime  # noqa: E402

runtime.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from benchmarks.common import report_header, time_fn, write_report  # noqa: E402
from wmplan.envs import registry  # noqa: E402


def bench_task(task: str, batch: int, steps: int, repeats: int, image_size: int) -> dict:
    env = registry.make(task, image_size=image_size)
    keys = jax.random.split(jax.random.key(0), batch)
    states = jax.jit(jax.vmap(env.reset))(keys)
    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)
    actions = jax.random.uniform(
        jax.random.key(1), (steps, batch, env.action_size), minval=low, maxval=high
    )

    def zero_ctrl(d, i):
        return jnp.zeros_like(d.ctrl)

    @jax.jit
    def physics(states):
        def one(state):
            model = env._model(state.info.get("scene"))

            def body(d, _):
                return env._physics_step(model, d, zero_ctrl), None

            return jax.lax.scan(body, state.pipeline_state, None, length=steps)[0]

        return jax.vmap(one)(states)

    @jax.jit
    def env_steps(states, actions):
        def body(s, a):
            return jax.vmap(env.step)(s, a), None

        return jax.lax.scan(body, states, actions)[0].obs["image"]

    @jax.jit
    def render_only(states):
        # Re-render the reset observations: the renderer alone, no physics.
        return jax.vmap(env.observe)(states)["image"]

    out = {
        "task": task,
        "batch": batch,
        "steps": steps,
        "image_size": image_size,
        "n_substeps": env.n_substeps,
    }
    out["physics"] = time_fn(physics, states, repeats=repeats)
    med = out["physics"]["median_s"]
    out["physics"]["control_steps_per_s"] = batch * steps / med
    out["physics"]["physics_steps_per_s"] = batch * steps * env.n_substeps / med
    out["env"] = time_fn(env_steps, states, actions, repeats=repeats)
    out["env"]["env_steps_per_s"] = batch * steps / out["env"]["median_s"]
    out["render"] = time_fn(render_only, states, repeats=repeats)
    out["render"]["frames_per_s"] = batch / out["render"]["median_s"]
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=["nav"])
    p.add_argument("--batch", nargs="+", type=int, default=[1, 64, 1024, 4096])
    p.add_argument("--steps", type=int, default=8, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--out", default=None, help="write JSON here")
    args = p.parse_args(argv)
    report = {
        **report_header(),
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "results": [],
    }
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}")
    hdr = (
        f"{'task':8s} {'B':>5s} {'physics ctrl/s':>15s} {'physics steps/s':>16s} "
        f"{'render fr/s':>12s} {'env steps/s':>12s} {'compile s':>10s}"
    )
    print(hdr)
    for task in args.tasks:
        for b in args.batch:
            r = bench_task(task, b, args.steps, args.repeats, args.image_size)
            report["results"].append(r)
            render = r.get("render", {}).get("frames_per_s", float("nan"))
            print(
                f"{task:8s} {b:5d} {r['physics']['control_steps_per_s']:15,.0f} "
                f"{r['physics']['physics_steps_per_s']:16,.0f} {render:12,.0f} "
                f"{r['env']['env_steps_per_s']:12,.0f} {r['env']['compile_s']:10.1f}",
                flush=True,
            )
    write_report(report, args.out)
    return report


if __name__ == "__main__":
    main()
