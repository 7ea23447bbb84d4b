"""MA-CBF and GCBF acting: the actions on fixed states equal a stored reference, the refinement's
re-packing of the agents still refining changes nothing, GCBF's explicit gradient equals autograd's.

``data/cbf_acting_reference.npz``: 256-agent observations after 200 unfiltered steps of each method
from the shipped checkpoint (seed 0, both worlds) and the actions the acting path gave on them before
the refinement dropped finished agents (padded-free flat path, every refining agent iterated to the
end), with (refining agents, iterations)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)  # the 2-core machine is shared: more threads only oversubscribe it

import maicbf_env
from maicbf_env.baselines import gcbf, macbf
from maicbf_env.learning import cbf_refine
from maicbf_env.learning.cbf_common import flatten_members, frozen, reference_action

REF = Path(__file__).parent / "data" / "cbf_acting_reference.npz"
KEYS = ["macbf_empty_256_200", "macbf_maze_256_200", "gcbf_empty_256_200", "gcbf_maze_256_200"]


@pytest.mark.parametrize("key", KEYS)
def test_actions_equal_the_stored_reference(key):
    ref = np.load(REF)
    method, world, n, _ = key.split("_")
    pol = {"macbf": macbf, "gcbf": gcbf}[method].load_policy(world=world)
    pol.reset(int(n), 0)  # GCBF's gradient noise: the generator as the reference had it
    u = pol.act(ref[f"obs__{key}"])
    refined, iterations = (int(v) for v in ref[f"info__{key}"])
    assert refined > 0 and pol.last_info["refined_agents"] == refined
    assert 0 < pol.last_info["iterations"] <= iterations  # it may stop once every agent has met its condition
    np.testing.assert_allclose(u, ref[f"act__{key}"], rtol=0, atol=1e-5)


class _NoSubset:
    """An objective without ``subset``: the refinement keeps every agent in the batch."""

    def __init__(self, objective):
        self.objective = objective

    def __call__(self, u):
        return self.objective(u)


def _refining_setup(method: str, world: str):
    ref = np.load(REF)
    obs = ref[f"obs__{method}_{world}_256_200"]
    mod = {"macbf": macbf, "gcbf": gcbf}[method]
    pol = mod.load_policy(world=world)
    net = pol.net
    o = torch.from_numpy(obs)
    u_ref = torch.from_numpy(reference_action(net.model, net.layout, obs).astype(np.float32))
    return pol, net, o, u_ref


@pytest.mark.parametrize("method", ["macbf", "gcbf"])
def test_dropping_finished_agents_changes_nothing(method, monkeypatch):
    # the same refinement with the finished agents dropped (re-packed batches) and kept (masked):
    # the same actions up to rounding, and the packed run did drop agents
    pol, net, o, u_ref = _refining_setup(method, "empty")
    packs = []
    orig = cbf_refine._Batch.pack
    monkeypatch.setattr(cbf_refine._Batch, "pack", lambda self, keep: (packs.append(int(keep.sum())), orig(self, keep)))
    with frozen(net), torch.inference_mode():
        fm = flatten_members(net.graph(o) if method == "gcbf" else net.members(o))
        if method == "macbf":
            u0 = net.action_flat(o, fm, u_ref)
            obj = pol.flat_violation_grad(o, fm, net.barrier_flat(fm.rel, fm.dist, fm.is_wall))
            run = lambda f: cbf_refine.refine_sgd(u0, f, 40, net.cfg.refine_lr)  # noqa: E731
        else:
            r0 = net.residual_flat(fm, u_ref)
            obj = pol.flat_violation_grad(o, fm, net.barrier_flat(fm.rel, fm), u_ref)

            def run(f):
                return cbf_refine.refine_adam(
                    r0, f, 30, net.cfg.refine_lr, noise=net.cfg.refine_noise, generator=torch.Generator().manual_seed(3)
                )

        packed, info_p = run(obj)
        assert packs, "the refinement never dropped an agent"
        kept, info_k = run(_NoSubset(obj))
    assert info_p["refined_agents"] == info_k["refined_agents"] > 0
    torch.testing.assert_close(packed, kept, rtol=0, atol=1e-5)
    assert bool((info_p["violation_after"] <= info_p["violation_before"]).all())


def test_gcbf_explicit_gradient_matches_autograd():
    env = maicbf_env.parallel_env(n_agents=64, world="maze", max_steps=3)
    sw = env.unwrapped.swarm
    sw.reset(seed=2)
    sw.state[:, 3:5] += 0.3 * np.random.default_rng(1).standard_normal((64, 2))
    obs = sw.observe()[0]
    pol = gcbf.load_policy(env, world="maze")
    net = pol.net
    o = torch.from_numpy(obs)
    u_ref = torch.from_numpy(reference_action(net.model, net.layout, obs).astype(np.float32))
    with torch.no_grad():
        fm = flatten_members(net.graph(o))
        h = net.barrier_flat(fm.rel, fm)
    r = (0.3 * torch.randn(64, 3, generator=torch.Generator().manual_seed(0))).requires_grad_(True)
    v_auto = pol.flat_violation(o, fm, h, u_ref)(r)
    (g_auto,) = torch.autograd.grad(v_auto.sum(), r)
    with torch.no_grad():
        obj = pol.flat_violation_grad(o, fm, h, u_ref)
        v, g = obj(r.detach())
        v_only = obj.value(r.detach())
    assert float(v_auto.detach().sum()) > 0
    torch.testing.assert_close(v, v_auto.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(v_only, v, rtol=0, atol=0)
    torch.testing.assert_close(g, g_auto, rtol=1e-4, atol=1e-4)
    rows = torch.nonzero(v > 0).squeeze(-1)[:5]  # the objective of some agents is theirs in the full one
    v_sub, g_sub = obj.subset(rows)(r.detach()[rows])
    torch.testing.assert_close(v_sub, v[rows], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(g_sub, g[rows], rtol=1e-5, atol=1e-6)
