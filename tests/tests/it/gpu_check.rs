//! The GPU check's own logic (`deploy/gpu-bundle/gpu_check.py`, run on a
//! GPU machine, not in CI): its safetensors reader gives a checkpoint's
//! weights as the learner loads them, and its summary renders every step —
//! passed, failed with a reason, or missing its figures — without failing.

use std::path::Path;
use std::process::Command;

use crate::support::procs::{serialized, temp_dir, trained, weights};
use dialnav_tests::workspace_root;

fn python(script: &str, arg: &Path) -> String {
    let o = Command::new("python3")
        .arg("-c")
        .arg(script)
        .arg(workspace_root().join("deploy/gpu-bundle"))
        .arg(arg)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

#[test]
fn its_safetensors_reader_gives_the_checkpoints_weights() {
    let _one = serialized();
    let dir = temp_dir("gpu-check-reader");
    let checkpoint = trained("joint", &dir);
    let out = python(
        "import sys, json; sys.path.insert(0, sys.argv[1]); import gpu_check as g; \
         w = g.safetensors(sys.argv[2] + '/model.safetensors'); \
         print(json.dumps({k: list(v) for k, v in w.items()}))",
        &checkpoint,
    );
    let read: serde_json::Map<String, serde_json::Value> = serde_json::from_str(&out).unwrap();
    let flat = weights(&checkpoint);
    assert_eq!(read.len(), flat.tensors.len());
    for (name, _, values) in &flat.tensors {
        let got: Vec<f32> = read[name]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(&got, values, "{name}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn its_summary_renders_passed_failed_and_empty_steps() {
    let out = python(
        "import sys; sys.path.insert(0, sys.argv[1]); import gpu_check as g; \
         print(g.summary({'device': 'cuda', 'bundle': 'x', 'seconds': 1.0, 'steps': { \
           'info': {'ok': True, 'cuda': '1 device(s)'}, \
           'equivalence': {'ok': False, 'why': 'learner local --device cuda: exit 2'}, \
           'speed': {'ok': True, 'rows': [{'device': 'cuda', 'bf16': 'off', 'update_seconds_per_4096': 0.01}]}, \
           'training': {'ok': False, 'why': 'timeout'}, \
           'scaling': {'ok': True, 'rows': [{'actors': 1, 'env_steps_per_second': 5000.0, 'predicted_f32': None}]}}}))",
        Path::new("-"),
    );
    for want in [
        "## info: ok",
        "## equivalence: FAILED",
        "why: learner local --device cuda: exit 2",
        "| cuda | off | 0.01 |",
        "## training: FAILED",
        "| 1 | 5,000 | — | — |",
    ] {
        assert!(out.contains(want), "{want:?} in\n{out}");
    }
}
