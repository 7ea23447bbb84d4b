"""A third-party MARL policy with and without ``ICBFSafetyWrapper``: stable-baselines3 PPO trained
(briefly) through SuperSuit, run through ``rollout`` both ways, printed as a table.

    python examples/wrap_third_party.py                        # train 20k agent-steps, then evaluate
    python examples/wrap_third_party.py --load outputs/sb3_ppo.zip --n-agents 64 --world maze

The protocol adapter ``maicbf_env.policies.as_policy`` turns anything with
``predict(obs, deterministic=True)`` (SB3), a torch module mapping (N, obs_dim) -> (N, m), or any
callable on the (N, obs_dim) batch into a ``BatchPolicy``; ``rollout(env, policy, safety="mpc-icbf")``
then wraps the env in ``ICBFSafetyWrapper`` — the filter only sees the commanded actions, so it
certifies whatever produced them.  TorchRL and RLlib policies go through the same door:

    # TorchRL: a TensorDictModule (or a plain nn.Module) producing physical-unit actions
    #   policy_module = TensorDictModule(actor_net, in_keys=["observation"], out_keys=["action"])
    #   pol = as_policy(lambda obs: policy_module(TensorDict({"observation": torch.as_tensor(obs)},
    #                                                        batch_size=[len(obs)]))["action"].detach().numpy())
    #   or, with the bare network:  pol = as_policy(actor_net)        # torch.nn.Module adapter
    # RLlib (new API stack): an RLModule's forward_inference gives the action-distribution inputs
    #   module = algo.get_module("shared_policy")
    #   def rllib_act(obs):
    #       out = module.forward_inference({"obs": torch.as_tensor(obs)})
    #       return out["action_dist_inputs"][:, :m].numpy()            # the Gaussian mean
    #   pol = as_policy(rllib_act)
    #   (old API stack: as_policy(lambda obs: algo.compute_actions(dict(enumerate(obs)), ...)) with a
    #    dict-returning callable works too: CallablePolicy detects dict policies.)
    # then, identically for all of them:
    #   rollout({"n_agents": 64, "world": "maze"}, pol, safety="mpc-icbf")

Seeding: SB3's ``PPO(..., seed=0)`` calls ``env.seed()``, which SuperSuit's ``ConcatVecEnv`` does not
have (AttributeError).  ``maicbf_env.utils.sb3_vec_env(env, seed=...)`` is the tiny helper that fixes
it (its VecEnv keeps the seed and hands it to the next ``reset``), so ``PPO(..., seed=seed)`` works.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def train_sb3(n_agents: int, world: str, steps: int, max_steps: int, seed: int, path: Path):
    import torch
    from stable_baselines3 import PPO

    import maicbf_env
    from maicbf_env.utils import sb3_vec_env

    torch.set_num_threads(1)
    env = maicbf_env.parallel_env(n_agents=n_agents, world=world, max_steps=max_steps)
    vec = sb3_vec_env(env, seed=seed)  # one sub-env per agent (parameter sharing), seedable
    model = PPO(
        "MlpPolicy",
        vec,
        n_steps=256,
        batch_size=256,
        n_epochs=5,
        learning_rate=3e-4,
        device="cpu",
        seed=seed,
        verbose=0,
    )
    model.learn(steps, progress_bar=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    vec.close()
    return model


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n-agents", type=int, default=16, help="agents in the evaluation episodes")
    p.add_argument("--world", choices=["empty", "maze", "paper_maze"], default="empty")
    p.add_argument("--train-agents", type=int, default=4)
    p.add_argument("--train-steps", type=int, default=20_000, help="SB3 timesteps (agent-steps)")
    p.add_argument("--steps", type=int, default=300, help="evaluation episode length")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--load", default=None, help="an SB3 PPO .zip to evaluate instead of training one")
    p.add_argument("--save", default="outputs/wrap_third_party/sb3_ppo.zip")
    args = p.parse_args(argv)

    from stable_baselines3 import PPO

    from maicbf_env.policies import as_policy
    from maicbf_env.runner import rollout

    if args.load:
        model = PPO.load(args.load, device="cpu")  # SB3's own (pickled) format: load only files you trust
    else:
        model = train_sb3(args.train_agents, args.world, args.train_steps, 200, args.seed, Path(args.save))
        print(f"trained SB3 PPO for {args.train_steps} agent-steps on {args.train_agents} agents -> {args.save}")
    policy = as_policy(model, name="sb3-ppo")  # SB3Policy: predict(obs, deterministic=True) on the batch

    env_kwargs = {"n_agents": args.n_agents, "world": args.world, "max_steps": args.steps}
    rows = []
    for safety in (None, "mpc-icbf"):
        res = rollout(env_kwargs, policy, safety=safety, seed=args.seed, progress=True)
        rows.append(res)
    print(f"\nSB3 PPO, N={args.n_agents}, {args.world} world, {args.steps} steps (dt 0.05 s), seed {args.seed}")
    print(
        "| filter | collision avoidance % | agents in collision | input violations | deadlocks | reach | "
        "min distance (m) | controller ms/step |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        m = r.metrics
        print(
            f"| {r.safety} | {m['collision_avoidance_pct']:.1f} | {m['n_collided']} | {m['input_violations']} | "
            f"{m['deadlocks']} | {m['reach_rate']:.3f} | {m['min_agent_distance']:.3f} | "
            f"{r.controller_ms_per_step:.2f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
