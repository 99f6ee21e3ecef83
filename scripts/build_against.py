#!/usr/bin/env python3
"""The logic of scripts/build-against, apart so that a test can run it.

    build_against.py tch TORCH_VERSION
        the tch release built for that PyTorch (exit 2 for one not in the
        table), e.g. 2.11.0 -> 0.24.0
    build_against.py manifest TORCH_VERSION < Cargo.toml > Cargo.toml
        the workspace manifest with tch and torch-sys pinned to that release
        and nothing else changed (exit 2 when the manifest has no such lines)

The table pairs each tch release with the PyTorch its torch-sys build script
checks for (its `TORCH_VERSION` constant); a PyTorch between two of them has
no tch release of its own.
"""

import re
import sys

TCH_FOR_TORCH = {
    "2.11.0": "0.24.0",
    "2.13.0": "0.26.0",
    "2.15.0": "0.27.0",
}


def tch_for(torch_version):
    base = torch_version.split("+")[0]
    if base not in TCH_FOR_TORCH:
        known = ", ".join(f"{t} (tch {c})" for t, c in TCH_FOR_TORCH.items())
        raise SystemExit(f"build-against: torch {torch_version} has no tch release in the table; known: {known}")
    return TCH_FOR_TORCH[base]


def manifest(text, tch):
    out, n = re.subn(r'(?m)^(tch|torch-sys) = "[^"]*"$', lambda m: f'{m.group(1)} = "={tch}"', text)
    if n != 2:
        raise SystemExit(f"build-against: the manifest pins tch and torch-sys on {n} lines, expected 2 (`tch = \"…\"`, `torch-sys = \"…\"`)")
    return out


def main():
    if len(sys.argv) != 3 or sys.argv[1] not in ("tch", "manifest"):
        print(__doc__, file=sys.stderr)
        return 2
    try:
        tch = tch_for(sys.argv[2])
        sys.stdout.write(tch + "\n" if sys.argv[1] == "tch" else manifest(sys.stdin.read(), tch))
    except SystemExit as e:
        print(e, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
