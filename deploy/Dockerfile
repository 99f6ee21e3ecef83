# syntax=docker/dockerfile:1
# One image for both binaries (`learner` is the entrypoint; `actor` beside
# it). Build from the repository root with BuildKit (Docker ≥ 23 uses it by
# default; buildah and podman read the same syntax):
#
#   docker build -f deploy/Dockerfile \
#     --build-arg GIT_REVISION="$(git rev-parse HEAD)" \
#     -t registry.example.com/dialnav:"$(git rev-parse --short=12 HEAD)" .
#
# The runtime stage's files come from deploy/runtime-files through
# deploy/assemble-runtime, the list deploy/test-image proves on a bare Debian
# root without a Docker daemon: the binaries, and libtorch with the CUDA
# libraries it links (PyPI's torch is the CUDA build; the same image runs the
# learner on a GPU), kept at the venv path the binaries' RUNPATH names.

FROM rust:1.95-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-venv \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
ARG GIT_REVISION=unknown
# The binaries report it (`learner --version`, dialnav_build_info).
ENV DIALNAV_GIT_REVISION=$GIT_REVISION
# pip's and cargo's caches, and target/, persist between builds; the
# binaries leave target/ through /runtime in the same step.
RUN --mount=type=cache,target=/root/.cache/pip \
    --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    bash -c 'source scripts/bootstrap \
      && cargo build --release --locked --bins \
      && deploy/assemble-runtime --check \
      && deploy/assemble-runtime --root /runtime'

FROM debian:bookworm-slim
ARG VERSION=0.1.0
ARG GIT_REVISION=unknown
LABEL org.opencontainers.image.title="dialnav" \
      org.opencontainers.image.description="Joint dialog-and-navigation policies: learner and actor" \
      org.opencontainers.image.version="$VERSION" \
      org.opencontainers.image.revision="$GIT_REVISION"
COPY deploy/runtime-files /usr/share/dialnav/runtime-files
RUN apt-get update \
 && apt-get install -y --no-install-recommends $(awk '$1 == "deb" { print $2 }' /usr/share/dialnav/runtime-files) \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --gid 10001 dialnav \
 && useradd --uid 10001 --gid 10001 --no-create-home --home-dir /work --shell /usr/sbin/nologin dialnav \
 && mkdir -p /work && chown 10001:10001 /work
COPY --from=build /runtime/ /
# Reproducible runs (see scripts/bootstrap): MKL's thread count and code path
# fixed rather than chosen by load and alignment.
ENV MKL_CBWR=AUTO MKL_DYNAMIC=FALSE
USER 10001:10001
WORKDIR /work
ENTRYPOINT ["/usr/local/bin/learner"]
