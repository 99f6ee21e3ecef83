"""Reads a run directory's TensorBoard scalars with TensorBoard's own
reader (EventAccumulator) and prints them as JSON: {tag: [[step, value],
...]}. Used by learner/tests/it/tensorboard.rs, in the venv scripts/test-venv
makes.

    python read_tensorboard.py RUN_DIR/tb
"""
import json
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def main():
    acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})
    acc.Reload()
    out = {tag: [[e.step, e.value] for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
