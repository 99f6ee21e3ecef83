//! `learner export`: for both methods and both layer orders, the ONNX model
//! passes `onnx.checker` and ONNX Runtime reproduces the checkpoint's logits
//! (within 1e-5) and actions over whole evaluation episodes
//! (`tests/python/onnx_check.py` on the export's trace); the robot-side
//! example (`examples/python/onnx_policy.py`, the .onnx and .json alone),
//! served to `learner eval --policy-server`, gives the checkpoint's own
//! evaluation episode for episode; configs and options the exporter does not
//! cover are refused with exit 2 and named.

use crate::support::procs;

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use dialnav_tests::workspace_root;
use procs::{Proc, bin, policy_stubs, serialized, temp_dir, test_python, trained, trained_with};

fn export(checkpoint: &Path, out: &Path, extra: &[&str]) -> Output {
    Command::new(bin("learner"))
        .arg("export")
        .arg("--checkpoint")
        .arg(checkpoint)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

#[test]
fn onnx_runtime_reproduces_the_checkpoints_logits_and_actions() {
    let _one = serialized();
    let dir = temp_dir("onnx-export");
    let cases = [("joint", ""), ("dp-p", ""), ("joint", "lstm_first = true")];
    for (method, policy) in cases {
        let checkpoint = trained_with(method, &dir, policy);
        let model = dir.join(format!("{method}{}.onnx", policy.len()));
        let o = export(&checkpoint, &model, &["--trace-episodes", "30"]);
        assert!(o.status.success(), "{}", text(&o));
        let printed = String::from_utf8_lossy(&o.stdout);
        assert!(
            printed.contains(&format!("model: {}", model.display())),
            "{printed}"
        );
        assert!(printed.contains("sidecar: "), "{printed}");
        let sidecar: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(model.with_extension("json")).unwrap())
                .unwrap();
        assert_eq!(sidecar["method"], method);
        let dim = sidecar["input_dim"].as_u64().unwrap();
        assert_eq!(dim, if method == "joint" { 79 } else { 75 });
        assert_eq!(sidecar["input"].as_array().unwrap().len() as u64, dim);
        // The paper's domain: E = 12 entities, N = 3 rooms, A = E + 2N + 2.
        assert_eq!(sidecar["actions"].as_array().unwrap().len(), 20);
        let outputs = if method == "joint" { 20 } else { 13 };
        assert_eq!(sidecar["outputs"].as_array().unwrap().len(), outputs);
        assert_eq!(sidecar["planner"].is_string(), method == "dp-p");
        assert_eq!(sidecar["domain"]["sha256"].as_str().unwrap().len(), 64);

        let Some(python) = test_python() else {
            continue;
        };
        let o = Command::new(&python)
            .arg(workspace_root().join("tests/python/onnx_check.py"))
            .arg(&model)
            .output()
            .unwrap();
        assert!(o.status.success(), "{method} {policy}: {}", text(&o));
        let report: serde_json::Value =
            serde_json::from_str(String::from_utf8_lossy(&o.stdout).trim()).unwrap();
        assert_eq!(report["episodes"], 30, "{report}");
        assert!(report["decisions"].as_u64().unwrap() >= 30, "{report}");
        assert!(
            report["max_abs_logit_diff"].as_f64().unwrap() <= 1e-5,
            "{report}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_robot_side_example_plays_the_checkpoints_evaluation() {
    let Some(python) = test_python() else {
        return;
    };
    let _one = serialized();
    let dir = temp_dir("onnx-robot");
    let stubs = policy_stubs(&python, &dir);
    for method in ["joint", "dp-p"] {
        let checkpoint = trained(method, &dir);
        let model = dir.join(format!("{method}.onnx"));
        let o = export(&checkpoint, &model, &[]);
        assert!(o.status.success(), "{}", text(&o));

        // One conversation in the terminal: turns from 0, the last one over.
        let o = Command::new(&python)
            .arg(workspace_root().join("examples/python/onnx_policy.py"))
            .arg("--model")
            .arg(&model)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", text(&o));
        let turns: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert!(!turns.is_empty() && turns.len() <= 50, "{turns:?}");
        for (i, t) in turns.iter().enumerate() {
            assert_eq!(t["turn"], i, "{t}");
            assert_eq!(t["session_over"], i + 1 == turns.len(), "{t}");
        }

        // Served as dialnav.v1.Policy: `learner eval` plays it episode for
        // episode as it plays the checkpoint.
        let mut server = Proc::spawn(
            Path::new("/usr/bin/env"),
            &[
                format!("DIALNAV_POLICY_STUBS={}", stubs.display()),
                python.display().to_string(),
                workspace_root()
                    .join("examples/python/onnx_policy.py")
                    .display()
                    .to_string(),
                "--model".into(),
                model.display().to_string(),
                "--serve".into(),
                "127.0.0.1:0".into(),
            ],
            &dir.join(format!("onnx-serve-{method}.log")),
        );
        let addr = server.line("listening on ", Duration::from_secs(60))["listening on ".len()..]
            .to_owned();
        let eval = |how: &[&str], file: &Path| {
            let o = Command::new(bin("learner"))
                .args(["eval", "--policy", method, "--episodes", "200", "--json"])
                .arg("--episodes-out")
                .arg(file)
                .args(how)
                .output()
                .unwrap();
            assert!(o.status.success(), "{how:?}: {}", text(&o));
            String::from_utf8(o.stdout).unwrap()
        };
        let (local_file, onnx_file) = (
            dir.join(format!("{method}-local.jsonl")),
            dir.join(format!("{method}-onnx.jsonl")),
        );
        let local = eval(&["--checkpoint", checkpoint.to_str().unwrap()], &local_file);
        let onnx = eval(&["--policy-server", &format!("http://{addr}")], &onnx_file);
        assert_eq!(local, onnx, "{method}: the printed evaluation");
        let (a, b) = (
            std::fs::read_to_string(&local_file).unwrap(),
            std::fs::read_to_string(&onnx_file).unwrap(),
        );
        assert_eq!(a.lines().count(), 200);
        assert_eq!(a, b, "{method}: episode by episode");
        server.signal("TERM");
        let _ = server.wait(Duration::from_secs(10));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn what_the_exporter_does_not_cover_is_refused_by_name() {
    let _one = serialized();
    let dir = temp_dir("onnx-refuse");
    let gru = trained_with("joint", &dir, "cell = \"gru\"");
    let out = dir.join("p.onnx");
    let o = export(&gru, &out, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("field `policy.cell`"), "{}", text(&o));
    assert!(!out.exists(), "nothing written for a refused export");

    let lstm = trained("joint", &dir);
    for (extra, out, named) in [
        (&["--opset", "9"][..], dir.join("p.onnx"), "--opset"),
        (&[][..], dir.join("p.txt"), "--out"),
        (&[][..], dir.join("missing/p.onnx"), "--out"),
    ] {
        let o = export(&lstm, &out, extra);
        assert_eq!(o.status.code(), Some(2), "{extra:?} {}", text(&o));
        assert!(text(&o).contains(named), "{}", text(&o));
    }
    let o = export(&dir, &out, &[]);
    assert_eq!(o.status.code(), Some(2), "not a checkpoint: {}", text(&o));
    let _ = std::fs::remove_dir_all(&dir);
}
