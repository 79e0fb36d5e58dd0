"""Why a policy laps with sampled actions long before it laps deterministically.

``python experiments/action_gap.py RUN_DIR [RUN_DIR ...] [--checkpoint latest]
[--samples 8]`` drives each run's policy (``a4wd_jax.evaluate``'s restore) from the
standing start in three ways and prints the laps:

* ``deterministic``: the evaluation protocol, ``clip(mean, -1, 1)`` (SB3's
  ``predict(deterministic=True)`` followed by its clip);
* ``mean action``: ``E[clip(u, -1, 1)]`` for ``u ~ N(mean, sigma)``, the action the
  car receives on average while training (`distributions.clipped_gaussian_mean`;
  Gaussian policies only);
* ``sampled``: ``--samples`` episodes with sampled actions, as in training (distance
  and lap time of each).

Along the deterministic lap it also prints, per action component, the policy's
sigma, the share of steps whose mean lies beyond a bound and the mean of
``|clip(mean) - E[clip(u)]|``: where these are large the deterministic lap drives a
car that training never drove (full torque where the sampled actions averaged less),
which is the study's finding (5) in the making. Reads committed runs only; nothing
is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from a4wd_jax import wrappers


def episode(env, act, key, steps: int):
    """One standing-start episode under ``act(state, key) -> action``: (telemetry,
    metrics, alive, observations) by `a4wd_jax.wrappers.scan_episode`, with a key
    per step and the policy's inputs."""
    reset_key, run_key = jax.random.split(key)
    (telemetry, metrics, obs), alive = wrappers.scan_episode(
        env,
        act,
        reset_key,
        steps,
        lambda state, nxt: (nxt.info["telemetry"], nxt.metrics, state.obs),
        act_key=run_key,
    )
    return telemetry, metrics, alive, obs


def drivers(trainer, params, stats):
    """The three ways to drive: name -> act(state, key)."""
    from a4wd_jax import distributions as dist
    from a4wd_jax import ppo

    config, model = trainer.config, trainer.model
    kind = config.policy_dist

    def head(state):
        return model.apply(params, ppo.observe(stats, state.obs, config))[0]

    out = {
        "deterministic": lambda s, k: dist.mode_action(kind, head(s)),
        "sampled": lambda s, k: jnp.clip(
            dist.to_action(kind, dist.sample(kind, head(s), k)), -1.0, 1.0
        ),
    }
    if kind in ("clipped_gaussian", "unclipped_gaussian"):

        def mean_action(s, k):
            mean, log_std = dist.split_head(head(s))
            return dist.clipped_gaussian_mean(mean, jnp.exp(log_std))

        out["mean action"] = mean_action
    return out


def gap_along(trainer, params, stats, telemetry_obs) -> dict:
    """Per component: sigma, share of steps with the mean beyond a bound, and the
    mean |clip(mean) - E[clip(u)]| over the deterministic lap's observations."""
    from a4wd_jax import distributions as dist
    from a4wd_jax import ppo

    config = trainer.config
    heads = trainer.model.apply(params, ppo.observe(stats, telemetry_obs, config))[0]
    mean, log_std = dist.split_head(heads)
    std = jnp.exp(log_std)
    gap = jnp.abs(jnp.clip(mean, -1, 1) - dist.clipped_gaussian_mean(mean, std))
    return {
        "sigma": np.asarray(std.mean(axis=0)),
        "beyond": np.asarray((jnp.abs(mean) > 1.0).mean(axis=0)),
        "gap": np.asarray(gap.mean(axis=0)),
    }


def report(run: Path, checkpoint: str, samples: int) -> None:
    from a4wd_jax.evaluate import restore
    from a4wd_jax.lap_results import episode_result

    trainer, params, stats, meta, label = restore(run, checkpoint)
    env = trainer.env
    names = list(env.action_names)
    steps = env.episode_length
    print(f"{run} ({label} policy, {meta.get('env_steps', '?')} env steps)")
    for name, act in drivers(trainer, params, stats).items():
        run_ep = jax.jit(lambda key, act=act: episode(env, act, key, steps))
        n = samples if name == "sampled" else 1
        laps = []
        for i in range(n):
            *out, obs_seen = jax.device_get(run_ep(jax.random.PRNGKey(i)))
            res = episode_result(env, *out)
            s = res["summary"]
            done = (
                f"{s['lap_time']:.2f} s" if s["finished"] else f"{s['distance']:.0f} m"
            )
            laps.append(done)
            if name == "deterministic":
                obs = obs_seen[np.asarray(out[2], bool)]
        print(f"  {name:>13}: " + ", ".join(laps))
    if trainer.config.policy_dist in ("clipped_gaussian", "unclipped_gaussian"):
        g = gap_along(trainer, params, stats, obs)
        print(
            "  along the deterministic lap, per component (" + ", ".join(names) + "):"
        )
        for key, text in (
            ("sigma", "policy sigma"),
            ("beyond", "mean beyond a bound"),
            ("gap", "|clip(mean) - E[clip(u)]|"),
        ):
            print(f"    {text:>26}: " + "  ".join(f"{v:.3f}" for v in g[key]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories")
    p.add_argument("--checkpoint", default="latest", help="best, latest or a file")
    p.add_argument("--samples", type=int, default=8, help="sampled episodes per run")
    args = p.parse_args(argv)
    for run in args.runs:
        report(run, args.checkpoint, args.samples)
    return 0


if __name__ == "__main__":
    sys.exit(main())
