//! A run's TensorBoard scalars (`RUN_DIR/tb/`), read back by TensorBoard's
//! own reader (`EventAccumulator`, PyPI `tensorboard` in the venv that
//! `scripts/test-venv` makes), equal the run's `updates.jsonl` and
//! `evals.jsonl` — every number, at its env steps — also after a resume,
//! which writes the kept rows back rather than adding a second copy.
//! Without that venv the test says so and passes, unless
//! `DIALNAV_REQUIRE_TEST_VENV` is set (`scripts/test` sets it).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The test venv's python, or `None` (with the reason printed) to skip.
fn test_python() -> Option<PathBuf> {
    let python = root().join("target/test-venv/bin/python");
    if python.exists() {
        return Some(python);
    }
    let why = format!(
        "{} is missing: run scripts/test-venv (scripts/test does)",
        python.display()
    );
    assert!(
        std::env::var_os("DIALNAV_REQUIRE_TEST_VENV").is_none(),
        "{why}"
    );
    eprintln!("skipped: {why}");
    None
}

/// Trains the easy variant to `steps` in `dir` (evaluating every 512 env
/// steps), resuming when `resume`.
fn train(dir: &Path, steps: &str, resume: bool) {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let config = std::env::temp_dir().join(format!("dialnav-tb-{}.toml", std::process::id()));
    let text = std::fs::read_to_string(data.join("easy.toml"))
        .unwrap()
        .replace("eval_interval = 10240", "eval_interval = 512")
        .replace("eval_episodes = 100", "eval_episodes = 5");
    std::fs::write(&config, text).unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_learner"));
    cmd.args(["local", "--total-steps", steps, "--run-dir"])
        .arg(dir)
        .env_remove("LD_LIBRARY_PATH");
    if resume {
        cmd.arg("--resume");
    } else {
        cmd.arg("--config")
            .arg(&config)
            .arg("--domain")
            .arg(data.join("two_rooms.toml"));
    }
    let o = cmd.output().expect("learner runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Every scalar TensorBoard reads from `dir/tb`: tag → [(step, value)].
fn read_back(python: &Path, dir: &Path) -> BTreeMap<String, Vec<(i64, f32)>> {
    let o = Command::new(python)
        .arg(root().join("tests/python/read_tensorboard.py"))
        .arg(dir.join("tb"))
        .output()
        .expect("the test venv's python runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("the reader prints JSON")
}

/// What the JSON logs say the scalars must be: `<prefix>/<field>` →
/// [(env_steps, value as f32)].
fn expected(dir: &Path) -> BTreeMap<String, Vec<(i64, f32)>> {
    let mut out: BTreeMap<String, Vec<(i64, f32)>> = BTreeMap::new();
    for (table, prefix) in [("updates", "train"), ("evals", "eval")] {
        let text = std::fs::read_to_string(dir.join(format!("{table}.jsonl"))).unwrap();
        for line in text.lines() {
            let row: serde_json::Value = serde_json::from_str(line).unwrap();
            let step = row["env_steps"].as_i64().unwrap();
            for (k, v) in row.as_object().unwrap() {
                if let (true, Some(x)) = (k != "env_steps", v.as_f64()) {
                    out.entry(format!("{prefix}/{k}"))
                        .or_default()
                        .push((step, x as f32));
                }
            }
        }
    }
    out
}

/// The same tags and steps, and values within one f32 step of each other:
/// the logs print f64s in decimal and the JSON parser reads them back
/// correctly rounded only to within a bit, which can move an f64 lying on an
/// f32 rounding boundary to the neighbouring f32.
fn assert_same(
    read: &BTreeMap<String, Vec<(i64, f32)>>,
    logged: &BTreeMap<String, Vec<(i64, f32)>>,
) {
    assert_eq!(
        read.keys().collect::<Vec<_>>(),
        logged.keys().collect::<Vec<_>>()
    );
    for (tag, values) in read {
        let want = &logged[tag];
        assert_eq!(values.len(), want.len(), "{tag}: {values:?} vs {want:?}");
        for (&(step, v), &(want_step, w)) in values.iter().zip(want) {
            assert_eq!(step, want_step, "{tag}");
            assert!(
                v.to_bits().abs_diff(w.to_bits()) <= 1,
                "{tag} at {step}: read {v}, logged {w}"
            );
        }
    }
}

#[test]
fn tensorboard_reads_every_logged_number_also_after_a_resume() {
    let Some(python) = test_python() else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("dialnav-tb-run-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    train(&dir, "1024", false);
    let first = read_back(&python, &dir);
    assert_same(&first, &expected(&dir));
    assert_eq!(first["train/value_loss"].len(), 2, "{first:?}");
    assert_eq!(
        first["eval/success_rate"]
            .iter()
            .map(|s| s.0)
            .collect::<Vec<_>>(),
        [512, 1024]
    );
    train(&dir, "1536", true);
    let resumed = read_back(&python, &dir);
    assert_same(&resumed, &expected(&dir));
    let steps: Vec<i64> = resumed["train/policy_loss"].iter().map(|s| s.0).collect();
    assert_eq!(steps, [512, 1024, 1536], "one row per update, none twice");
    let _ = std::fs::remove_dir_all(&dir);
}
