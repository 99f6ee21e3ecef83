# Padding and calls of bucket plans for the bench's rollouts (segment lengths from
# DIALNAV_BENCH_SEGMENTS_JSON, docs/results/update/bench_segment_lengths.json): the
# least-cost buckets of common/src/agent/sequence.rs (`plan_buckets`: cuts only between
# lengths, rows and lengths from a coarse grid), the same with cuts between any two
# segments, and with exact row counts. Plain Python: python3 docs/results/update/bucket_padding.py
# (lstm_alternatives.py plans its calls with `plan` from here.)
import json, os

T = 128
LENGTHS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "bench_segment_lengths.json")


def up(x, step):
    return -(-x // step) * step


def coarse(x, min_step):
    return up(x, max((1 << (x - 1).bit_length()) // 8, min_step))


def plan(lens, cost, any_cut=False, rows_of=lambda s: coarse(s, 8)):
    """The least-cost buckets (steps, rows) of segment lengths sorted longest first, in
    order; by default `plan_buckets`'s."""
    cuts = list(range(len(lens) + 1)) if any_cut else \
        [i for i in range(len(lens)) if i == 0 or lens[i] != lens[i - 1]] + [len(lens)]
    shape = lambda i, j: (min(coarse(lens[cuts[i]], 1), T), rows_of(cuts[j] - cuts[i]))
    best = [(0, 0)] * len(cuts)
    for j in range(1, len(cuts)):
        best[j] = min((best[i][0] + cost + shape(i, j)[0] * shape(i, j)[1], i) for i in range(j))
    out, j = [], len(cuts) - 1
    while j > 0:
        out.append(shape(best[j][1], j))
        j = best[j][1]
    return out[::-1]


if __name__ == "__main__":
    lengths = json.load(open(LENGTHS))
    valid = sum(map(sum, lengths))
    print(f"{len(lengths)} rollouts\n")
    print("| plan | call cost | calls per pass | padded / valid row-steps | distinct shapes |")
    print("| --- | --- | --- | --- | --- |")
    for name, any_cut, rows_of in [("plan_buckets (cuts between lengths, coarse rows)", False, lambda s: coarse(s, 8)),
                                   ("cuts between any segments, coarse rows", True, lambda s: coarse(s, 8)),
                                   ("cuts between lengths, exact rows", False, lambda s: s)]:
        for cost in (100, 200, 400):
            plans = [plan(l, cost, any_cut, rows_of) for l in lengths]
            print(f"| {name} | {cost} | {sum(map(len, plans)) / len(plans):.1f} | "
                  f"{sum(a * b for p in plans for a, b in p) / valid:.3f} | {len({c for p in plans for c in p})} |")
