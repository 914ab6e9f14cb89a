"""Network sizing presets from the paper's appendix B, and parameter counting.

- ``paper``: width 160 (MT10), 150 (MT50), 200 (push); Mint 3 layers, every other method 6, as
  appendix B states. Appendix B also says this keeps "about the same number of total
  parameters as Mint"; at these widths it does not: the 6-layer baselines have 3-18% of Mint's
  parameters on MT10 and MT50 and independent networks 1.6-1.7x (``parameter_table``).
- ``matched``: the Mint kinds (``mint``, ``mint_hyper``, ``goal_mint``) as in ``paper``; every
  other method 6 layers with its width chosen so that its total parameter count (actor + twin
  critics) is within 10% of the reference's (``preset`` refuses otherwise): Mint's on MT10 and
  MT50, goal-conditioned Mint's (the 200-bucket ``push`` network) on the pushing suites.
  ``mint_hyper`` is therefore *not* matched (3.15x Mint's count on MT10, 0.67x on MT50). It is
  not the paper's either: the paper's many-task Mint (eq. 4, ``T_M z_k``) is the per-task table,
  ``mint``; ``mint_hyper`` generates each map from a task embedding through ``gen_hidden``
  units, so every ``M_k - I`` lies in one affine subspace of dimension ``gen_hidden`` (the
  generator's last layer and its bias), and with more tasks than that (MT50 at the default 32)
  the maps are not arbitrary per task (Lemma 1 does not hold for it).
- ``same_depth``: every method 3 layers at the paper's width (figure 4, right).
"""

from __future__ import annotations

import dataclasses

import torch

from mintrl.nn.functional import GOAL_KINDS, KINDS
from mintrl.sac.config import OTHER_DEPTH, PAPER_DEPTH, PAPER_WIDTH, PRESETS, SACConfig
from mintrl.sac.networks import SACNetworks

#: Methods compared on task-indexed suites (generated Mint is for many tasks/goals).
TASK_METHODS = tuple(k for k in KINDS if k not in GOAL_KINDS)
REFERENCE = "mint"
TOLERANCE = 0.10


@dataclasses.dataclass(frozen=True, kw_only=True)
class Domain:
    name: str
    num_tasks: int
    obs_dim: int = 39
    act_dim: int = 4
    goal_dim: int = 0


DOMAINS = {"MT10": Domain(name="MT10", num_tasks=10), "MT50": Domain(name="MT50", num_tasks=50)}


def domain_for(suite: str, num_tasks: int) -> Domain:
    """The sizing domain of a run's suite: ``push``/``push10`` size as push (``push`` with the
    4-d goal), MT50 as MT50, every other suite (MT10, MT10-dup, custom) as MT10."""
    from mintrl.envs import push  # numpy and Meta-World only

    s = suite.lower()
    if s.startswith("push"):
        return Domain(name="push", num_tasks=num_tasks, goal_dim=push.GOAL_DIM if s == "push" else 0)
    return Domain(name="MT50" if s == "mt50" else "MT10", num_tasks=num_tasks)


def total_parameters(cfg: SACConfig, domain: Domain) -> int:
    """Learned parameters of actor + twin critics (targets and temperatures not counted)."""
    with torch.device("meta"):
        nets = SACNetworks(cfg, obs_dim=domain.obs_dim, act_dim=domain.act_dim,
                           num_tasks=domain.num_tasks, goal_dim=domain.goal_dim)
    return sum(p.numel() for m in (nets.actor, nets.q1, nets.q2) for p in m.parameters())


def _matched_width(cfg: SACConfig, domain: Domain, target: int) -> int:
    """Smallest width whose parameter count is >= target, then the closer of it and width-1."""
    lo, hi = 1, 8
    while total_parameters(dataclasses.replace(cfg, hidden=hi), domain) < target:
        lo, hi = hi, hi * 2
    while lo < hi:
        mid = (lo + hi) // 2
        if total_parameters(dataclasses.replace(cfg, hidden=mid), domain) < target:
            lo = mid + 1
        else:
            hi = mid
    counts = {w: total_parameters(dataclasses.replace(cfg, hidden=w), domain)
              for w in (max(1, lo - 1), lo)}
    return min(counts, key=lambda w: abs(counts[w] - target))


def preset(method: str, domain: Domain | str, name: str = "paper",
           base: SACConfig | None = None) -> SACConfig:
    """The SAC config of ``method`` under preset ``name`` for ``domain``."""
    dom = DOMAINS[domain] if isinstance(domain, str) else domain
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    base = base or SACConfig()
    width = PAPER_WIDTH.get(dom.name, base.hidden)
    depth = 3 if name == "same_depth" else PAPER_DEPTH.get(method, OTHER_DEPTH)
    cfg = dataclasses.replace(base, method=method, hidden=width, depth=depth)
    if name == "matched" and method not in PAPER_DEPTH:
        ref_method, ref_dom = reference(dom)
        target = total_parameters(preset(ref_method, ref_dom, "paper", base), ref_dom)
        cfg = dataclasses.replace(cfg, hidden=_matched_width(cfg, dom, target))
        n = total_parameters(cfg, dom)
        if abs(n / target - 1) > TOLERANCE:
            raise ValueError(f"matched preset: {method} on {dom.name} gets {n} parameters at width "
                             f"{cfg.hidden}, more than {TOLERANCE:.0%} from {ref_method}'s {target}")
    return cfg


def reference(dom: Domain) -> tuple[str, Domain]:
    """The network the ``matched`` preset sizes the other methods against, and its domain:
    Mint on the task suites, goal-conditioned Mint of the 200-bucket ``push`` suite on pushing."""
    if dom.name == "push":
        from mintrl.envs import push  # numpy and Meta-World only

        return "goal_mint", Domain(name="push", num_tasks=push.NUM_BUCKETS, goal_dim=push.GOAL_DIM)
    return REFERENCE, dom


def parameter_table(domain: str) -> list[dict[str, object]]:
    """One row per (preset, method): width, depth, parameter count, ratio to Mint's."""
    dom = DOMAINS[domain]
    ref = total_parameters(preset(REFERENCE, dom, "paper"), dom)
    rows: list[dict[str, object]] = []
    for name in PRESETS:
        for method in TASK_METHODS:
            cfg = preset(method, dom, name)
            n = total_parameters(cfg, dom)
            rows.append({"preset": name, "method": method, "hidden": cfg.hidden,
                         "depth": cfg.depth, "parameters": n, "ratio_to_mint": n / ref})
    return rows
