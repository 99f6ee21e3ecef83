#!/usr/bin/env python3
"""Exact expected metrics by propagating the full probability distribution
(no sampling), written separately from refsim.py's sampling code so that the
two cross-check each other.  Only the domain loader and the shortest-path
helper are shared.

Proximity E[co/len] is linear in co for each termination time, so every
merged state carries (probability, probability-weighted co-step sum) instead
of a distribution over co counts.

Uses two facts that follow from the spec: (a) feedback is positive/negative
exactly when a requirement entity is heard (the flip only swaps the sign), so
the sign never matters to rd-el / rd-sr / random, nor to success, length or
proximity; (b) house values never matter to those statistics, only `edges`.

    python3 exact.py [--policy rd-el|rd-sr|random|all] [--goto-self-wander]
"""
import argparse
import itertools
import json
import math
from collections import defaultdict

from refsim import DEFAULTS, DEFAULT_DOMAIN, load_domain, next_hop


_CACHE = {}


def env_outcomes(house, N, cfg, robot, user, ft, kind, arg, e_room, self_wander):
    key = (house.name, robot, user, ft, kind, arg, e_room, self_wander)
    r = _CACHE.get(key)
    if r is None:
        r = _CACHE[key] = _env_outcomes(house, N, cfg, robot, user, ft, kind, arg, e_room, self_wander)
    return r


def _env_outcomes(house, N, cfg, robot, user, ft, kind, arg, e_room, self_wander):
    """Distribution over (robot, user, follow_target, heard) after one
    non-report step (section 4 incl. the wander rule)."""
    co = robot == user
    outs = []
    is_goto = kind == "goto"
    if kind == "inform":
        if co:
            ph = cfg["p_hear_same_room"] if e_room == robot else cfg["p_hear_other_room"]
            outs = [(ph, robot, user, ft, True), (1 - ph, robot, user, ft, False)]
        else:
            outs = [(1.0, robot, user, ft, False)]
    elif kind == "guidance":
        outs = [(1.0, robot, user, arg if (co and arg != robot) else ft, False)]
    elif kind == "stay":
        outs = [(1.0, robot, user, ft, False)]
    elif kind == "goto":
        if arg == robot:
            outs = [(1.0, robot, user, ft, False)]
            if self_wander:
                is_goto = False
        else:
            nxt = next_hop(house, robot, arg, N)
            pn = cfg["p_nav_success"]
            for pr, r2 in ((pn, nxt), (1 - pn, robot)):
                if co:
                    if ft == arg:
                        noise = cfg["p_user_follow_noise"]
                        us = [(1 - noise, nxt, ft)] + [(noise / (N - 1), x, ft) for x in range(N) if x != nxt]
                    else:
                        pu = cfg["p_user_follow_unguided"]
                        us = [(pu, nxt, None), (1 - pu, user, None)]
                else:
                    us = [(1.0, user, ft)]
                for pu_, u2, f2 in us:
                    if u2 == arg or r2 != u2:
                        f2 = None
                    outs.append((pr * pu_, r2, u2, f2, False))
    else:
        raise ValueError(kind)
    if is_goto:
        return outs
    res = []
    pw = cfg["p_user_wander"]
    for p, r, u, f, h in outs:
        if r == u and house.adj[u]:
            res.append((p * (1 - pw), r, u, f, h))
            nb = house.adj[u]
            for v in nb:
                res.append((p * pw / len(nb), r, v, None, h))
        else:
            res.append((p, r, u, f, h))
    return res


class Acc:
    def __init__(self):
        self.s = self.l = self.p = self.m = 0.0

    def add(self, prob, success, length, co_mass):
        """co_mass = sum over the merged paths of path-probability * co-steps."""
        self.m += prob
        self.s += prob * success
        self.l += prob * length
        self.p += co_mass / length


def init_dist(dom, cfg):
    e = dom.entrance
    ps = cfg["p_user_start_with_robot"]
    others = [r for r in range(dom.N) if r != e]
    return [(ps, e, e)] + [((1 - ps) / len(others), e, u) for u in others]


# ---------------- RD+P -------------------------------------------------------
def rd_exact(dom, cfg, house, Q, repeats, self_wander, acc, weight):
    """Policy state: (ri, stage, ei, n, gotos).  stage: 0 plan, 1 goto, 2 inform, 3 report."""
    N, k, T = dom.N, cfg["num_requirements"], cfg["max_steps"]
    qpos = {e: i for i, e in enumerate(Q)}
    full = (1 << len(Q)) - 1
    order = [dom.entrance] + [r for r in range(N) if r != dom.entrance]

    def decide(ps, robot):
        ri, stage, ei, n, gotos = ps
        while True:
            if stage == 3:
                return ("report", None), ps
            r = order[ri]
            if stage == 0:
                if robot == r:
                    stage, ei, n = 2, 0, 0
                    continue
                return ("guidance", r), (ri, 1, 0, 0, 0)
            if stage == 1:
                if robot == r or gotos >= 2 * N + 2:
                    stage, ei, n = 2, 0, 0
                    continue
                return ("goto", r), (ri, 1, 0, 0, gotos + 1)
            if stage == 2:
                ents = dom.room_entities[r]
                if ei >= len(ents):
                    if ri + 1 >= N:
                        stage = 3
                        continue
                    ri, stage = ri + 1, 0
                    continue
                return ("inform", ents[ei]), ps

    dist = defaultdict(lambda: [0.0, 0.0])
    for p, r, u in init_dist(dom, cfg):
        dist[((0, 0, 0, 0, 0), r, u, None, 0)][0] += p * weight
    for t in range(T):
        nd = defaultdict(lambda: [0.0, 0.0])
        for (ps, robot, user, ft, D), (pm, cm) in dist.items():
            act, ps2 = decide(ps, robot)
            kind, arg = act
            if kind == "report":
                acc.add(pm, 1.0 if D == full else 0.0, t + 1, cm + pm * (robot == user))
                continue
            e_room = dom.entities[arg][0] if kind == "inform" else None
            for p, r2, u2, f2, heard in env_outcomes(house, N, cfg, robot, user, ft, kind, arg, e_room, self_wander):
                D2 = D
                fb = False
                if kind == "inform" and heard and arg in qpos:
                    D2 = D | (1 << qpos[arg])
                    fb = True
                ps3 = ps2
                if kind == "inform":
                    ri, stage, ei, n, gotos = ps2
                    n += 1
                    if bin(D2).count("1") >= k:  # tracker pos/neg set == D
                        ps3 = (ri, 3, ei, n, gotos)
                    elif repeats is None or fb or n >= repeats:
                        ps3 = (ri, 2, ei + 1, 0, gotos)
                    else:
                        ps3 = (ri, 2, ei, n, gotos)
                q = pm * p
                cq = (cm + pm * (r2 == u2)) * p
                if t + 1 >= T:
                    acc.add(q, 0.0, T, cq)
                else:
                    cell = nd[(ps3, r2, u2, f2, D2)]
                    cell[0] += q
                    cell[1] += cq
        dist = nd


# ---------------- random -----------------------------------------------------
def random_exact(dom, cfg, house, qcount, self_wander, acc, weight):
    """Entities are exchangeable under the uniform policy, so only the number
    of requirement entities per room (qcount) and of delivered ones per room
    matter.  State: (robot, user, ft, delivered-per-room)."""
    N, T, A = dom.N, cfg["max_steps"], dom.A
    nent = [len(x) for x in dom.room_entities]
    dist = defaultdict(lambda: [0.0, 0.0])
    for p, r, u in init_dist(dom, cfg):
        dist[(r, u, None, (0,) * N)][0] += p * weight
    qtot = sum(qcount)
    for t in range(T):
        nd = defaultdict(lambda: [0.0, 0.0])
        for (robot, user, ft, dl), (pm, cm) in dist.items():
            # report
            acc.add(pm / A, 1.0 if sum(dl) == qtot else 0.0, t + 1, (cm + pm * (robot == user)) / A)
            acts = []
            for x in range(N):
                new = qcount[x] - dl[x]
                if new:
                    acts.append((new, "inform", x, x))     # undelivered requirement entity
                if nent[x] - new:
                    acts.append((nent[x] - new, "inform", x, None))  # delivering nothing new
            for x in range(N):
                acts.append((1, "guidance", x, None))
                acts.append((1, "goto", x, None))
            acts.append((1, "stay", None, None))
            for mult, kind, arg, newroom in acts:
                e_room = arg if kind == "inform" else None
                karg = None if kind == "inform" else arg
                for p, r2, u2, f2, heard in env_outcomes(house, N, cfg, robot, user, ft, kind, karg, e_room, self_wander):
                    dl2 = dl
                    if heard and newroom is not None:
                        dl2 = tuple(d + (1 if i == newroom else 0) for i, d in enumerate(dl))
                    w = mult / A * p
                    q = pm * w
                    cq = (cm + pm * (r2 == u2)) * w
                    if t + 1 >= T:
                        acc.add(q, 0.0, T, cq)
                    else:
                        cell = nd[(r2, u2, f2, dl2)]
                        cell[0] += q
                        cell[1] += cq
        dist = nd


def run(policy, dom, cfg, self_wander=False):
    acc = Acc()
    H = len(dom.houses)
    # group houses by topology (values do not matter)
    topo = defaultdict(list)
    for h in dom.houses:
        topo[tuple(tuple(a) for a in h.adj)].append(h)
    k = cfg["num_requirements"]
    Qs = list(itertools.combinations(range(dom.E), k))
    for key, hs in topo.items():
        house = hs[0]
        w_h = len(hs) / H
        if policy in ("rd-el", "rd-sr"):
            rep = None if policy == "rd-el" else cfg["rd_max_repeats"]
            for Q in Qs:
                rd_exact(dom, cfg, house, list(Q), rep, self_wander, acc, w_h / len(Qs))
        else:
            comp = defaultdict(int)
            for Q in Qs:
                c = [0] * dom.N
                for e in Q:
                    c[dom.entities[e][0]] += 1
                comp[tuple(c)] += 1
            for c, cnt in comp.items():
                random_exact(dom, cfg, house, c, self_wander, acc, w_h * cnt / len(Qs))
    return {"policy": policy, "goto_self_wander": self_wander, "mass": acc.m, "success_rate": acc.s, "episode_length": acc.l,
            "proximity_rate": acc.p}


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="all")
    ap.add_argument("--domain", default=DEFAULT_DOMAIN)
    ap.add_argument("--goto-self-wander", action="store_true")
    a = ap.parse_args()
    dom = load_domain(a.domain)
    cfg = dict(DEFAULTS)
    pols = ["rd-el", "rd-sr", "random"] if a.policy == "all" else [a.policy]
    for p in pols:
        print(json.dumps(run(p, dom, cfg, a.goto_self_wander)))
