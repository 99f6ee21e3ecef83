# One image for both binaries. Build from the repository root:
#   docker build -f deploy/Dockerfile -t dialnav:latest .
# The binaries find libtorch through their rpath, which points into the
# project venv at /src/.venv: the runtime stage keeps torch's lib directory
# at that same path.
FROM rust:1.95-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-venv && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN bash -c 'source scripts/bootstrap && cargo build --release --locked --bins'
RUN python3 - <<'PY'
import pathlib, shutil, glob
lib = pathlib.Path(glob.glob("/src/.venv/lib/python3*/site-packages/torch/lib")[0])
dst = pathlib.Path("/torchlib") / lib.relative_to("/")
shutil.copytree(lib, dst)
PY

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends libgomp1 ca-certificates && rm -rf /var/lib/apt/lists/* \
 && useradd --uid 10001 --create-home dialnav
COPY --from=build /torchlib/ /
COPY --from=build /src/target/release/learner /src/target/release/actor /usr/local/bin/
# Reproducible runs (see scripts/bootstrap): MKL's thread count and code path
# fixed rather than chosen by load and alignment.
ENV MKL_CBWR=AUTO MKL_DYNAMIC=FALSE
USER 10001
WORKDIR /home/dialnav
ENTRYPOINT ["/usr/local/bin/learner"]
