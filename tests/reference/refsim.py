#!/usr/bin/env python3
"""Independent reference implementation of ENV_SPEC.md v1 (real-estate agent domain).

Standard library only.  Sections referenced below are those of ENV_SPEC.md.

    python3 refsim.py --policy rd-el --episodes 20000 --seed 12345

Interpretation choices are documented in NOTES.md next to this file.
"""
from __future__ import annotations

import argparse
import json
import math
import random
import statistics
import sys
import tomllib
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_DOMAIN = str(Path(__file__).resolve().parents[2] / "common" / "data" / "real_estate.toml")

# Every default named in `code font` in the spec.
DEFAULTS: dict = {
    "num_requirements": 3,
    "p_user_start_with_robot": 0.5,
    "p_hear_same_room": 0.9,
    "p_hear_other_room": 0.2,
    "p_feedback_flip": 0.1,
    "p_nav_success": 0.9,
    "p_user_follow_noise": 0.05,
    "p_user_follow_unguided": 0.5,
    "p_user_wander": 0.05,
    "max_steps": 50,
    "rd_max_repeats": 2,
    "step_cost": 0.01,   # "every other step costs -0.01"
    "r_max": 1.0,        # "a full success earns R_max = 1.0"
}

FEEDBACKS = ("none", "positive", "negative")
TRACKER_STATES = ("unknown", "informed", "positive", "negative")


# --------------------------------------------------------------------------
# Section 1: the domain file
# --------------------------------------------------------------------------
class DomainError(ValueError):
    pass


@dataclass
class House:
    name: str
    adj: list            # adj[room] = sorted list of neighbour room indices
    values: list         # values[entity] = the house's value (string)
    edges: list          # list of (i, j) room-index pairs as given


@dataclass
class Domain:
    path: str
    rooms: list
    entrance: int
    entities: list       # entities[e] = (room_index, slot_name, [values])
    room_entities: list  # room_entities[r] = [entity indices of room r]
    houses: list
    dist: dict = field(default_factory=dict)

    @property
    def E(self):
        return len(self.entities)

    @property
    def N(self):
        return len(self.rooms)

    @property
    def A(self):
        return self.E + 2 * self.N + 2

    # action index helpers (section 3)
    def a_inform(self, e):
        return e

    def a_guidance(self, r):
        return self.E + r

    def a_goto(self, r):
        return self.E + self.N + r

    @property
    def a_stay(self):
        return self.E + 2 * self.N

    @property
    def a_report(self):
        return self.E + 2 * self.N + 1

    def decode(self, a):
        E, N = self.E, self.N
        if 0 <= a < E:
            return ("inform", a)
        if E <= a < E + N:
            return ("guidance", a - E)
        if E + N <= a < E + 2 * N:
            return ("goto", a - E - N)
        if a == E + 2 * N:
            return ("stay", None)
        if a == E + 2 * N + 1:
            return ("report", None)
        raise ValueError(f"action index {a} out of range 0..{self.A - 1}")

    def action_name(self, a, house: House | None = None):
        kind, arg = self.decode(a)
        if kind == "inform":
            r, slot, vals = self.entities[arg]
            v = house.values[arg] if house is not None else "<value>"
            return f"inform-{self.rooms[r]}-{slot}-{v}"
        if kind in ("guidance", "goto"):
            return f"{kind}-{self.rooms[arg]}-none-none"
        return f"{kind}-none-none-none"


def _err(path, house, fld, msg):
    return DomainError(f"{path}: house {house!r}: field {fld!r}: {msg}")


def load_domain(path: str) -> Domain:
    with open(path, "rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as ex:
            raise DomainError(f"{path}: house None: field None: TOML error: {ex}") from None
    if data.get("schema_version") != 1:
        raise _err(path, None, "schema_version", f"expected 1, got {data.get('schema_version')!r}")
    rooms = data.get("rooms")
    if not isinstance(rooms, list) or not rooms or not all(isinstance(r, str) for r in rooms):
        raise _err(path, None, "rooms", "must be a non-empty list of strings")
    if len(set(rooms)) != len(rooms):
        raise _err(path, None, "rooms", "room names must be unique")
    ridx = {r: i for i, r in enumerate(rooms)}
    entrance = data.get("entrance")
    if entrance not in ridx:
        raise _err(path, None, "entrance", f"{entrance!r} is not a listed room")
    slots = data.get("slots")
    if not isinstance(slots, dict):
        raise _err(path, None, "slots", "missing [slots.<room>] tables")
    for r in slots:
        if r not in ridx:
            raise _err(path, None, f"slots.{r}", "slots given for a room that is not listed")
    entities = []
    room_entities = [[] for _ in rooms]
    for ri, r in enumerate(rooms):
        table = slots.get(r)
        if not isinstance(table, dict) or len(table) == 0:
            raise _err(path, None, f"slots.{r}", "every room needs at least one slot")
        for sname, vals in table.items():  # tomllib keeps file order
            if not isinstance(vals, list) or not all(isinstance(v, str) for v in vals):
                raise _err(path, None, f"slots.{r}.{sname}", "must be a list of strings")
            if len(vals) < 2:
                raise _err(path, None, f"slots.{r}.{sname}", "every slot needs at least two values")
            if len(set(vals)) != len(vals):
                raise _err(path, None, f"slots.{r}.{sname}", "values must be unique")
            room_entities[ri].append(len(entities))
            entities.append((ri, sname, list(vals)))
    houses_raw = data.get("houses")
    if not isinstance(houses_raw, list) or not houses_raw:
        raise _err(path, None, "houses", "need at least one [[houses]] entry")
    houses = []
    seen = set()
    for hi, h in enumerate(houses_raw):
        name = h.get("name")
        if not isinstance(name, str) or not name:
            raise _err(path, f"#{hi}", "name", "missing house name")
        if name in seen:
            raise _err(path, name, "name", "house names must be unique")
        seen.add(name)
        edges_raw = h.get("edges")
        if not isinstance(edges_raw, list):
            raise _err(path, name, "edges", "must be a list of [room, room] pairs")
        adj = [set() for _ in rooms]
        edges = []
        for ed in edges_raw:
            if not (isinstance(ed, list) and len(ed) == 2):
                raise _err(path, name, "edges", f"bad edge {ed!r}")
            a, b = ed
            for x in (a, b):
                if x not in ridx:
                    raise _err(path, name, "edges", f"{x!r} is not a listed room")
            if a == b:
                raise _err(path, name, "edges", f"self-loop on {a!r}")
            i, j = ridx[a], ridx[b]
            adj[i].add(j)
            adj[j].add(i)
            edges.append((i, j))
        # connectivity
        seen_r = {0}
        dq = deque([0])
        while dq:
            u = dq.popleft()
            for v in adj[u]:
                if v not in seen_r:
                    seen_r.add(v)
                    dq.append(v)
        if len(seen_r) != len(rooms):
            missing = [rooms[i] for i in range(len(rooms)) if i not in seen_r]
            raise _err(path, name, "edges", f"graph is not connected (unreachable: {missing})")
        vals_t = h.get("values")
        if not isinstance(vals_t, dict):
            raise _err(path, name, "values", "missing [houses.values.<room>] tables")
        for r in vals_t:
            if r not in ridx:
                raise _err(path, name, f"values.{r}", "not a listed room")
        hv = []
        for e, (ri, sname, vals) in enumerate(entities):
            rt = vals_t.get(rooms[ri], {})
            for k in rt:
                if k not in slots[rooms[ri]]:
                    raise _err(path, name, f"values.{rooms[ri]}.{k}", "not a listed slot")
            if sname not in rt:
                raise _err(path, name, f"values.{rooms[ri]}.{sname}", "missing value")
            v = rt[sname]
            if v not in vals:
                raise _err(path, name, f"values.{rooms[ri]}.{sname}", f"{v!r} is not one of {vals}")
            hv.append(v)
        houses.append(House(name=name, adj=[sorted(s) for s in adj], values=hv, edges=edges))
    dom = Domain(path=path, rooms=list(rooms), entrance=ridx[entrance], entities=entities,
                 room_entities=room_entities, houses=houses)
    return dom


def bfs_dist(house: House, target: int, n: int):
    d = [math.inf] * n
    d[target] = 0
    dq = deque([target])
    while dq:
        u = dq.popleft()
        for v in house.adj[u]:
            if d[v] == math.inf:
                d[v] = d[u] + 1
                dq.append(v)
    return d


def next_hop(house: House, src: int, dst: int, n: int) -> int:
    """First room on a shortest path src -> dst; ties: lowest room index."""
    d = bfs_dist(house, dst, n)
    cands = [v for v in house.adj[src] if d[v] == d[src] - 1]
    return min(cands)


# --------------------------------------------------------------------------
# Sections 2-5: the simulator
# --------------------------------------------------------------------------
class EpisodeOver(Exception):
    pass


class Env:
    def __init__(self, domain: Domain, cfg: dict | None = None, split: list | None = None,
                 goto_self_wander: bool = False):
        self.d = domain
        self.cfg = dict(DEFAULTS)
        if cfg:
            self.cfg.update(cfg)
        if split:
            names = {h.name: h for h in domain.houses}
            self.split = [names[s] for s in split]
        else:
            self.split = list(domain.houses)
        self.goto_self_wander = goto_self_wander
        self._hop_cache = {}

    def _next(self, src, dst):
        key = (self.house.name, src, dst)
        if key not in self._hop_cache:
            self._hop_cache[key] = next_hop(self.house, src, dst, self.d.N)
        return self._hop_cache[key]

    def reset(self, seed):
        c, d = self.cfg, self.d
        self.rng = rng = random.Random(seed)
        # 1. house
        self.house = rng.choice(self.split)
        # 2. requirements: distinct entities without replacement, then values
        self.Q = rng.sample(range(d.E), c["num_requirements"])
        self.req = {}
        for e in self.Q:
            self.req[e] = rng.choice(d.entities[e][2])
        self.Qset = set(self.Q)
        # 3. robot room
        self.robot = d.entrance
        # 4. user room
        if rng.random() < c["p_user_start_with_robot"]:
            self.user = d.entrance
        else:
            self.user = rng.choice([r for r in range(d.N) if r != d.entrance])
        self.follow_target = None
        self.D = set()
        self.t = 0
        self.done = False
        return self._obs("none")

    def _obs(self, feedback):
        return {"robot_room": self.robot, "user_present": self.robot == self.user,
                "feedback": feedback, "t": self.t}

    def step(self, a):
        if self.done:
            raise EpisodeOver("step() after the episode ended")
        c, d, rng = self.cfg, self.d, self.rng
        kind, arg = d.decode(a)
        co = self.robot == self.user
        self.t += 1
        feedback = "none"
        terminated = False
        reward = -c["step_cost"]
        is_goto = kind == "goto"
        if kind == "inform":
            e = arg
            if co:
                p = c["p_hear_same_room"] if d.entities[e][0] == self.robot else c["p_hear_other_room"]
                heard = rng.random() < p
                if heard and e in self.Qset:
                    self.D.add(e)
                    match = self.house.values[e] == self.req[e]
                    if rng.random() < c["p_feedback_flip"]:
                        match = not match
                    feedback = "positive" if match else "negative"
        elif kind == "guidance":
            if co and arg != self.robot:
                self.follow_target = arg
        elif kind == "goto":
            r = arg
            if r == self.robot:
                # "nothing happens (as stay)"
                if self.goto_self_wander:
                    is_goto = False
            else:
                nxt = self._next(self.robot, r)
                if rng.random() < c["p_nav_success"]:
                    self.robot = nxt
                if co:
                    if self.follow_target == r:
                        if rng.random() < 1.0 - c["p_user_follow_noise"]:
                            self.user = nxt
                        else:
                            self.user = rng.choice([x for x in range(d.N) if x != nxt])
                    else:
                        if rng.random() < c["p_user_follow_unguided"]:
                            self.user = nxt
                        self.follow_target = None
                # if not co the user stays
                if self.user == r or self.robot != self.user:
                    self.follow_target = None
        elif kind == "stay":
            pass
        elif kind == "report":
            terminated = True
            reward = c["r_max"] * len(self.D) / len(self.Q)
        # wander rule
        if (not is_goto) and (not terminated) and self.robot == self.user:
            if rng.random() < c["p_user_wander"]:
                nbrs = self.house.adj[self.user]
                if nbrs:
                    self.user = rng.choice(nbrs)
                self.follow_target = None
        truncated = (not terminated) and self.t >= c["max_steps"]
        self.done = terminated or truncated
        success = terminated and self.D == self.Qset
        info = {"success": success, "user_room": self.user, "co": self.robot == self.user}
        return self._obs(feedback), reward, terminated, truncated, info


# --------------------------------------------------------------------------
# Section 6: dialog state tracker and policy inputs
# --------------------------------------------------------------------------
class Tracker:
    def __init__(self, E):
        self.state = ["unknown"] * E

    def update(self, domain: Domain, action: int, feedback: str):
        kind, e = domain.decode(action)
        if kind != "inform":
            return
        if feedback in ("positive", "negative"):
            self.state[e] = feedback
        elif self.state[e] == "unknown":
            self.state[e] = "informed"

    def n_with_feedback(self):
        return sum(1 for s in self.state if s in ("positive", "negative"))


def joint_input(domain: Domain, cfg: dict, obs: dict, tracker: Tracker, prev_action, with_user=True):
    N, A = domain.N, domain.A
    v = [0.0] * N
    v[obs["robot_room"]] = 1.0
    if with_user:
        v.append(1.0 if obs["user_present"] else 0.0)
        ur = [0.0] * N
        if obs["user_present"]:
            ur[obs["robot_room"]] = 1.0
        v += ur
    for s in tracker.state:
        oh = [0.0] * 4
        oh[TRACKER_STATES.index(s)] = 1.0
        v += oh
    fb = [0.0] * 3
    fb[FEEDBACKS.index(obs["feedback"])] = 1.0
    v += fb
    pa = [0.0] * A
    if prev_action is not None:
        pa[prev_action] = 1.0
    v += pa
    v.append(obs["t"] / cfg["max_steps"])
    return v


# --------------------------------------------------------------------------
# Section 7: planner and baselines; section 8: metrics
# --------------------------------------------------------------------------
class Runner:
    """Drives one episode and records the section-8 statistics."""

    def __init__(self, env: Env, seed):
        self.env = env
        self.obs = env.reset(seed)
        self.tracker = Tracker(env.d.E)
        self.prev_action = None
        self.steps = 0
        self.co_steps = 0
        self.success = False
        self.ret = 0.0
        self.actions = []

    def act(self, a):
        obs, r, term, trunc, info = self.env.step(a)
        self.tracker.update(self.env.d, a, obs["feedback"])
        self.obs = obs
        self.prev_action = a
        self.steps += 1
        self.ret += r
        self.actions.append(a)
        if info["co"]:
            self.co_steps += 1
        if term or trunc:
            self.success = info["success"]
            raise EpisodeOver
        return obs

    def result(self):
        return {"success": 1.0 if self.success else 0.0, "length": self.steps,
                "proximity": self.co_steps / self.steps, "return": self.ret}


def planner(run: Runner, r: int):
    d = run.env.d
    if run.obs["robot_room"] == r:
        return
    run.act(d.a_guidance(r))
    gotos = 0
    while run.obs["robot_room"] != r and gotos < 2 * d.N + 2:
        run.act(d.a_goto(r))
        gotos += 1


def rd_policy(run: Runner, repeats: int | None):
    """RD+P.  repeats=None: episode-length variant (inform once);
    repeats=k: success-rate variant (re-inform up to k times in a row)."""
    d, c = run.env.d, run.env.cfg
    k = c["num_requirements"]
    start = run.obs["robot_room"]
    order = [start] + [r for r in range(d.N) if r != start]
    for r in order:
        planner(run, r)
        for e in d.room_entities[r]:
            n = 0
            while True:
                run.act(d.a_inform(e))
                n += 1
                if run.tracker.n_with_feedback() >= k:
                    run.act(d.a_report)
                if repeats is None:
                    break
                if run.tracker.state[e] in ("positive", "negative") or n >= repeats:
                    break
    run.act(d.a_report)


def random_policy(run: Runner, prng: random.Random):
    A = run.env.d.A
    while True:
        run.act(prng.randrange(A))


def run_episode(env: Env, policy: str, seed: int):
    run = Runner(env, seed)
    try:
        if policy == "rd-el":
            rd_policy(run, None)
        elif policy == "rd-sr":
            rd_policy(run, env.cfg["rd_max_repeats"])
        elif policy == "random":
            random_policy(run, random.Random(f"policy:{seed}"))
        else:
            raise ValueError(f"unknown policy {policy!r}")
    except EpisodeOver:
        pass
    return run.result()


def mean_se(xs):
    m = statistics.fmean(xs)
    se = statistics.stdev(xs) / math.sqrt(len(xs)) if len(xs) > 1 else 0.0
    return m, se


def evaluate(env: Env, policy: str, episodes: int, seed: int):
    res = [run_episode(env, policy, seed + i) for i in range(episodes)]
    s, s_se = mean_se([r["success"] for r in res])
    l, l_se = mean_se([r["length"] for r in res])
    p, p_se = mean_se([r["proximity"] for r in res])
    return {"policy": policy, "episodes": episodes, "success_rate": s, "success_se": s_se,
            "episode_length": l, "length_se": l_se, "proximity_rate": p, "proximity_se": p_se}


def parse_set(items):
    out = {}
    for it in items or []:
        k, _, v = it.partition("=")
        if k not in DEFAULTS:
            raise SystemExit(f"unknown parameter {k!r}")
        out[k] = type(DEFAULTS[k])(float(v)) if isinstance(DEFAULTS[k], int) else float(v)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", required=True, choices=["rd-el", "rd-sr", "random"])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="episode i uses random.Random(seed + i)")
    ap.add_argument("--domain", default=DEFAULT_DOMAIN)
    ap.add_argument("--split", default=None, help="comma-separated house names (default: all)")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a default")
    ap.add_argument("--goto-self-wander", action="store_true",
                    help="alternative reading: a goto to the robot's own room is a stay for the wander rule")
    args = ap.parse_args(argv)
    dom = load_domain(args.domain)
    env = Env(dom, parse_set(args.set), args.split.split(",") if args.split else None,
              goto_self_wander=args.goto_self_wander)
    print(json.dumps(evaluate(env, args.policy, args.episodes, args.seed)))


if __name__ == "__main__":
    main()
