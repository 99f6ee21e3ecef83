#!/usr/bin/env python3
"""Failure breakdown of a learned Joint Policy (docs/RESULTS.md).

    python3 scripts/failures.py CHECKPOINT EPISODES

Plays evaluation episodes 0..EPISODES-1 of set 0 with `learner transcript`
(target/release/learner) and counts how the failures end (reported too early,
truncated) and, for each requirement missed, whether it was never said, said
only while apart, said with the user present but from another room, or said
with the user present in its room and not heard (and how often).
"""
import re, subprocess, sys, collections
if len(sys.argv) != 3:
    sys.exit(__doc__)
ckpt, n = sys.argv[1], int(sys.argv[2])
lb = "target/release/learner"
stats = collections.Counter()
for seed in range(n):
    out = subprocess.run([lb, "transcript", "--policy", "joint", "--checkpoint", ckpt, "--seed", str(seed)],
                         capture_output=True, text=True).stdout.splitlines()
    req = re.search(r"the user requires (.*)$", out[1]).group(1)
    q = [m.group(1) + "-" + m.group(2) for m in re.finditer(r"(\w+)-(\w+)=\S+ \(house", req)]
    m = re.match(r"start: robot in (\w+), user in (\w+)", out[2])
    co = m.group(1) == m.group(2); here = m.group(1)
    said_co_other = set()
    delivered, said_co, said_apart = set(), collections.Counter(), set()
    reported, t = False, 0
    i = 3
    while i < len(out):
        line = out[i]
        mm = re.match(r"t=\s*(\d+)\s+Robot: \[(\S+)\]", line)
        if not mm:
            i += 1; continue
        t = int(mm.group(1)); act = mm.group(2)
        if act.startswith("report"):
            reported = True; break
        fb = out[i + 1]; rooms = out[i + 2]
        parts = act.split("-")
        if parts[0] == "inform":
            e = parts[1] + "-" + parts[2]
            if co and parts[1] == here: said_co[e] += 1
            elif co: said_co_other.add(e)
            else: said_apart.add(e)
            fm = re.search(r"User:\s+\[(positive|negative)-(\w+)-(\w+)-", fb)
            if fm: delivered.add(fm.group(2) + "-" + fm.group(3))
        rm = re.search(r"rooms: robot (\w+), user (\w+)", rooms)
        co = rm.group(1) == rm.group(2); here = rm.group(1)
        i += 3
    missed = [e for e in q if e not in delivered]
    stats["episodes"] += 1
    if not missed and reported:
        stats["success"] += 1; continue
    stats["failed"] += 1
    if not reported: stats["failed: truncated at the step limit"] += 1
    elif not missed: stats["failed: other"] += 1
    else: stats["failed: reported with requirements missing"] += 1
    for e in missed:
        stats["missed requirements"] += 1
        if said_co[e] > 0: stats[f"missed: said with the user present in its room, not heard (said {min(said_co[e],3)}{'+' if said_co[e]>=3 else ''}x)"] += 1
        elif e in said_co_other: stats["missed: said with the user present, only from another room"] += 1
        elif e in said_apart: stats["missed: said only while apart"] += 1
        else: stats["missed: never said"] += 1
for k, v in sorted(stats.items()): print(f"{v:6d}  {k}")
