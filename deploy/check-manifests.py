"""The deployment's rules that schemas do not check, on manifests rendered by
`kubectl kustomize` (deploy/check passes them as files):

- every pod meets Pod Security "restricted" (runAsNonRoot, no privilege
  escalation, ALL capabilities dropped, a RuntimeDefault seccomp profile, no
  host namespaces or hostPath volumes) and our own rules on top: a read-only
  root file system, no service-account token, a registry-qualified image with
  a fixed tag pulled IfNotPresent, memory request = limit for the learner, a
  grace period of at least 90 s for it;
- the PrometheusRule's groups equal deploy/monitoring/alerts.yaml's;
- the Dockerfile has its syntax line and no heredoc, and the build context
  leaves out the venv, target/ and .git.

`--self-test` first checks that the rules catch a manifest that breaks each.
Exit status: 0 all hold, 1 a rule broken (each named with its object).
"""

import copy
import pathlib
import sys

import yaml

REPO = pathlib.Path(__file__).resolve().parent.parent
POD_KINDS = {"Deployment", "StatefulSet", "Job", "DaemonSet", "ReplicaSet", "Pod", "CronJob"}


def pod_spec(obj):
    kind = obj["kind"]
    if kind == "Pod":
        return obj["spec"]
    if kind == "CronJob":
        return obj["spec"]["jobTemplate"]["spec"]["template"]["spec"]
    return obj["spec"]["template"]["spec"]


def check_pod(name, obj, problems):
    spec = pod_spec(obj)
    psc = spec.get("securityContext") or {}
    say = lambda what: problems.append(f"{name}: {what}")
    for key in ("hostNetwork", "hostPID", "hostIPC"):
        if spec.get(key):
            say(f"{key} is set")
    for v in spec.get("volumes") or []:
        if "hostPath" in v:
            say(f"volume {v['name']} is a hostPath")
    if spec.get("automountServiceAccountToken") is not False:
        say("automountServiceAccountToken is not false")
    for c in (spec.get("initContainers") or []) + spec["containers"]:
        cname = f"{name} container {c['name']}"
        sc = c.get("securityContext") or {}
        merged = {**psc, **sc}
        if merged.get("runAsNonRoot") is not True:
            problems.append(f"{cname}: runAsNonRoot is not true")
        if merged.get("runAsUser") == 0:
            problems.append(f"{cname}: runAsUser is 0")
        if sc.get("privileged"):
            problems.append(f"{cname}: privileged")
        if sc.get("allowPrivilegeEscalation") is not False:
            problems.append(f"{cname}: allowPrivilegeEscalation is not false")
        caps = sc.get("capabilities") or {}
        if "ALL" not in (caps.get("drop") or []):
            problems.append(f"{cname}: capabilities do not drop ALL")
        if set(caps.get("add") or []) - {"NET_BIND_SERVICE"}:
            problems.append(f"{cname}: adds capabilities {caps['add']}")
        seccomp = (merged.get("seccompProfile") or {}).get("type")
        if seccomp not in ("RuntimeDefault", "Localhost"):
            problems.append(f"{cname}: seccompProfile is {seccomp!r}, not RuntimeDefault")
        if sc.get("readOnlyRootFilesystem") is not True:
            problems.append(f"{cname}: readOnlyRootFilesystem is not true")
        image = c.get("image", "")
        last = image.rsplit("/", 1)[-1]
        if "/" not in image or "." not in image.split("/")[0] or ":" not in last or last.endswith(":latest"):
            problems.append(f"{cname}: image {image!r} is not REGISTRY/NAME:TAG with a fixed tag")
        if c.get("imagePullPolicy") != "IfNotPresent":
            problems.append(f"{cname}: imagePullPolicy is {c.get('imagePullPolicy')!r}")
        if "livenessProbe" not in c:
            problems.append(f"{cname}: no livenessProbe")
    if obj["kind"] == "StatefulSet":
        if (spec.get("terminationGracePeriodSeconds") or 30) < 90:
            say("terminationGracePeriodSeconds below 90 (the learner's stop takes up to 65 s)")
        for c in spec["containers"]:
            r = c.get("resources") or {}
            req, lim = (r.get("requests") or {}).get("memory"), (r.get("limits") or {}).get("memory")
            if req is None or req != lim:
                say(f"container {c['name']}: memory request {req} != limit {lim}")


def check_documents(docs, problems):
    kinds = set()
    for obj in docs:
        if not obj:
            continue
        kinds.add(obj["kind"])
        name = f"{obj['kind']}/{obj['metadata']['name']}"
        if obj["kind"] in POD_KINDS:
            check_pod(name, obj, problems)
        if obj["kind"] == "Namespace":
            problems.append(f"{name}: a Namespace in the manifests (kubectl delete -k would delete the run's volume with it)")
        if obj["kind"] == "Service" and obj["metadata"]["name"] == "dialnav-learner":
            if obj["spec"].get("clusterIP") != "None":
                problems.append(f"{name}: the StatefulSet's governing Service is not headless")
        if obj["kind"] == "PrometheusRule":
            alerts = yaml.safe_load((REPO / "deploy/monitoring/alerts.yaml").read_text())
            if obj["spec"]["groups"] != alerts["groups"]:
                problems.append(f"{name}: its groups differ from deploy/monitoring/alerts.yaml")
    for want in ("StatefulSet", "Job", "NetworkPolicy", "Service"):
        if want not in kinds:
            problems.append(f"no {want} in the manifests")


def check_image_files(problems):
    dockerfile = (REPO / "deploy/Dockerfile").read_text()
    if not dockerfile.startswith("# syntax=docker/dockerfile:1"):
        problems.append("deploy/Dockerfile: the first line is not `# syntax=docker/dockerfile:1`")
    if "<<" in dockerfile:
        problems.append("deploy/Dockerfile: a heredoc (other builders read its lines as instructions)")
    if "deploy/assemble-runtime --root" not in dockerfile:
        problems.append("deploy/Dockerfile: the runtime files do not come from deploy/assemble-runtime")
    ignored = (REPO / ".dockerignore").read_text().split()
    for entry in (".git", ".venv", "target", "runs"):
        if entry not in ignored:
            problems.append(f".dockerignore: lacks {entry}")


def self_test(docs):
    """Each rule catches a manifest that breaks it."""
    breakages = {
        "allowPrivilegeEscalation": lambda c, s: c["securityContext"].pop("allowPrivilegeEscalation"),
        "capabilities": lambda c, s: c["securityContext"].pop("capabilities"),
        "seccompProfile": lambda c, s: (c["securityContext"].pop("seccompProfile"), s["securityContext"].pop("seccompProfile")),
        "readOnlyRootFilesystem": lambda c, s: c["securityContext"].update(readOnlyRootFilesystem=False),
        "automountServiceAccountToken": lambda c, s: s.pop("automountServiceAccountToken"),
        "image": lambda c, s: c.update(image="dialnav:latest"),
        "hostPath": lambda c, s: s["volumes"].append({"name": "h", "hostPath": {"path": "/"}}),
    }
    failed = []
    for rule, breakage in breakages.items():
        broken = copy.deepcopy(docs)
        target = next(d for d in broken if d and d["kind"] == "StatefulSet")
        spec = pod_spec(target)
        breakage(spec["containers"][0], spec)
        problems = []
        check_documents(broken, problems)
        if not any(rule in p for p in problems):
            failed.append(rule)
    return failed


def main():
    args = sys.argv[1:]
    run_self_test = "--self-test" in args
    files = [a for a in args if a != "--self-test"]
    problems = []
    check_image_files(problems)
    for f in files:
        docs = list(yaml.safe_load_all(pathlib.Path(f).read_text()))
        if run_self_test:
            missed = self_test(docs)
            if missed:
                problems.append(f"{f}: the self-test's broken manifests passed for {', '.join(missed)}")
        before = len(problems)
        check_documents(docs, problems)
        if len(problems) == before:
            print(f"check-manifests: {f}: every rule holds")
    for p in problems:
        print(f"check-manifests: {p}", file=sys.stderr)
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
