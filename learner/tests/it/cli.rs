//! The `learner` command-line contract: JSON keys, exit codes, messages.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn learner(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_learner"))
        .args(args)
        .env_remove("LD_LIBRARY_PATH")
        .env_remove("RUST_BACKTRACE")
        .output()
        .expect("learner runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn temp_file(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dialnav-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

const KEYS: [&str; 8] = [
    "policy",
    "episodes",
    "success_rate",
    "success_se",
    "episode_length",
    "length_se",
    "proximity_rate",
    "proximity_se",
];

#[test]
fn eval_json_has_the_contract_keys_for_every_rule_policy() {
    for policy in ["random", "rd-el", "rd-sr"] {
        let o = learner(&["eval", "--policy", policy, "--episodes", "200", "--json"]);
        assert!(o.status.success(), "{policy}: {}", stderr(&o));
        let last = stdout(&o).lines().last().unwrap().to_owned();
        let v: serde_json::Value = serde_json::from_str(&last).unwrap();
        for key in KEYS {
            assert!(v.get(key).is_some(), "{policy}: no `{key}` in {last}");
        }
        assert_eq!(v["policy"], policy);
        assert_eq!(v["episodes"], 200);
        let sr = v["success_rate"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&sr));
    }
}

#[test]
fn eval_is_deterministic_and_the_seed_selects_the_set() {
    let run = |seed: &str| {
        stdout(&learner(&[
            "eval",
            "--policy",
            "random",
            "--episodes",
            "300",
            "--seed",
            seed,
            "--json",
        ]))
    };
    assert_eq!(run("4"), run("4"));
    assert_ne!(run("4"), run("5"));
}

#[test]
fn eval_prints_a_table_by_default() {
    let o = learner(&["eval", "--policy", "rd-sr", "--episodes", "50"]);
    assert!(o.status.success());
    let out = stdout(&o);
    assert!(
        out.contains("RD+P (success rate)") && out.contains("proximity rate"),
        "{out}"
    );
}

#[test]
fn a_broken_domain_file_exits_2_naming_file_house_and_field() {
    let text = dialnav_common::env::domain::PAPER_DOMAIN_TOML.replacen(
        "view = \"ordinary\"",
        "view = \"panoramic\"",
        1,
    );
    let err = refused_domain("broken_domain.toml", &text);
    assert!(err.contains("broken_domain.toml"), "{err}");
    assert!(err.contains("house \"maple-01\""), "{err}");
    assert!(err.contains("houses[0].values.livingroom.view"), "{err}");
    assert_eq!(
        err.lines().filter(|l| l.starts_with("error")).count(),
        1,
        "{err}"
    );
}

#[test]
fn a_domain_over_the_room_limit_exits_2_without_panicking() {
    // 300 rooms in a chain, one slot each: only the room count is wrong.
    let rooms: Vec<String> = (0..300).map(|r| format!("\"r{r}\"")).collect();
    let mut text = format!(
        "schema_version = 1\nentrance = \"r0\"\nrooms = [{}]\n",
        rooms.join(", ")
    );
    for r in 0..300 {
        text += &format!("[slots.r{r}]\ns = [\"x\", \"y\"]\n");
    }
    let edges: Vec<String> = (1..300)
        .map(|r| format!("[\"r{}\", \"r{r}\"]", r - 1))
        .collect();
    let values: Vec<String> = (0..300)
        .map(|r| format!("r{r} = {{ s = \"x\" }}"))
        .collect();
    text += &format!(
        "[[houses]]\nname = \"big\"\nedges = [{}]\nvalues = {{ {} }}\n",
        edges.join(", "),
        values.join(", ")
    );
    let err = refused_domain("rooms_300.toml", &text);
    assert!(err.contains("rooms_300.toml"), "{err}");
    assert!(err.contains("300 rooms, at most 32 are supported"), "{err}");
}

/// `learner eval --domain` on a domain file `name` holding `text`: it must
/// exit 2 without a panic; returns its stderr.
fn refused_domain(name: &str, text: &str) -> String {
    let path = temp_file(name, text);
    let o = learner(&[
        "eval",
        "--policy",
        "rd-el",
        "--episodes",
        "10",
        "--domain",
        path.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        !err.contains("panicked") && !err.contains("backtrace"),
        "{err}"
    );
    err
}

#[test]
fn a_domain_file_missing_keys_or_missing_altogether_exits_2() {
    let path = temp_file("short.toml", "schema_version = 1\nrooms = [\"a\"]\n");
    let o = learner(&[
        "eval",
        "--policy",
        "rd-el",
        "--domain",
        path.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("short.toml"));
    let o = learner(&[
        "eval",
        "--policy",
        "rd-el",
        "--domain",
        "/nonexistent/domain.toml",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("/nonexistent/domain.toml"));
}

#[test]
fn a_bad_env_config_exits_2_naming_the_field() {
    let path = temp_file("env.toml", "p_nav_success = 1.2\n");
    let o = learner(&[
        "eval",
        "--policy",
        "rd-el",
        "--env-config",
        path.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("p_nav_success") && stderr(&o).contains("env.toml"),
        "{}",
        stderr(&o)
    );
    let path = temp_file("env2.toml", "p_nav = 0.9\n");
    let o = learner(&[
        "eval",
        "--policy",
        "rd-el",
        "--env-config",
        path.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("p_nav"), "{}", stderr(&o));
}

#[test]
fn unknown_policy_and_bad_options_exit_2() {
    assert_eq!(
        learner(&["eval", "--policy", "no-such-policy"])
            .status
            .code(),
        Some(2)
    );
    assert_eq!(
        learner(&["eval", "--policy", "rd-el", "--episodes", "0"])
            .status
            .code(),
        Some(2)
    );
    assert_eq!(learner(&["eval"]).status.code(), Some(2));
}

#[test]
fn transcript_prints_the_papers_dialog_acts() {
    let o = learner(&["transcript", "--policy", "rd-el", "--seed", "3"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("Robot: [inform-livingroom-"), "{out}");
    assert!(out.contains("report-none-none-none"), "{out}");
    assert!(
        out.contains("User:  [") && out.contains("rooms: robot "),
        "{out}"
    );
    assert!(out.contains("outcome: "), "{out}");
}

#[test]
fn baselines_writes_a_table_json_and_csv() {
    let dir = std::env::temp_dir().join(format!("dialnav-baselines-{}", std::process::id()));
    let o = learner(&[
        "baselines",
        "--episodes",
        "100",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.contains("RD+P (episode length)")
            && out.contains("RD+P (success rate)")
            && out.contains("Random")
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("baselines.json")).unwrap())
            .unwrap();
    assert_eq!(json.as_array().unwrap().len(), 3);
    let csv = std::fs::read_to_string(dir.join("baselines.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4);
}

/// `baselines --checkpoint`: a mean-across-seeds row only over checkpoints
/// of distinct training seeds — a run's best and last are one seed, not two.
#[test]
fn baselines_pools_checkpoints_of_one_group_only_across_distinct_seeds() {
    let one = train_seeded("cpu", "baselines-seed1", 1);
    let two = train_seeded("cpu", "baselines-seed2", 2);
    let (config, domain) = easy_config();
    // The runs' own `[env]` (10-step episodes), as an env-config file.
    let config: toml::Table = toml::from_str(&std::fs::read_to_string(config).unwrap()).unwrap();
    let env = temp_file(
        "easy_env.toml",
        &toml::to_string(config["env"].as_table().unwrap()).unwrap(),
    );
    let table = |checkpoints: &[PathBuf]| {
        let mut args = vec![
            "baselines".to_owned(),
            "--episodes".to_owned(),
            "20".to_owned(),
            "--domain".to_owned(),
            domain.display().to_string(),
            "--env-config".to_owned(),
            env.display().to_string(),
        ];
        for c in checkpoints {
            args.extend(["--checkpoint".to_owned(), c.display().to_string()]);
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = learner(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        stdout(&o)
    };
    let out = table(&[one.join("best"), one.join("last")]);
    assert!(out.contains("Joint Policy ("), "{out}");
    assert!(
        !out.contains("across"),
        "one seed's best and last pooled: {out}"
    );
    // The two runs share a config of their own (not a preset): one group.
    let out = table(&[one.join("last"), two.join("last")]);
    assert!(
        out.contains("Joint Policy · own config (mean ± SE across 2 seeds)"),
        "{out}"
    );
    for dir in [one, two] {
        let _ = std::fs::remove_dir_all(dir);
    }
}

/// The line of `learner info`'s output `out` that starts with `prefix`.
fn info_line<'a>(out: &'a str, prefix: &str) -> &'a str {
    out.lines()
        .find(|l| l.starts_with(prefix))
        .unwrap_or_else(|| panic!("no line starting {prefix:?} in: {out}"))
}

#[test]
fn info_finds_libtorch_without_ld_library_path() {
    let o = learner(&["info"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("1 + 2 + 3 = 6"), "{}", stdout(&o));
    // This machine's CPU and whether it has the instructions bf16 needs.
    if Path::new("/proc/cpuinfo").exists() {
        let out = stdout(&o);
        let cpu = info_line(&out, "cpu: ");
        assert!(
            cpu.contains("logical CPU(s)") && cpu.contains("avx512_bf16"),
            "{cpu}"
        );
        // `bf16 = "auto"` picks bf16 exactly where the CPU line lists bf16
        // instructions (and `--device auto` trains on the CPU).
        let flags = cpu.rsplit_once("; ").map_or("", |(_, flags)| flags);
        let has_bf16 = flags
            .split(", ")
            .any(|f| f == "avx512_bf16" || f == "amx_bf16");
        let cpu_device = info_line(&out, "device: ").ends_with("trains on cpu");
        let want = if has_bf16 && cpu_device {
            "bf16"
        } else {
            "f32"
        };
        assert_eq!(
            info_line(&out, "bf16: "),
            format!("bf16: ppo.bf16 = \"auto\" computes the update in {want} here")
        );
    }
}

#[test]
fn info_says_whether_cuda_is_loaded_and_which_device_auto_picks() {
    let o = learner(&["info"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    let cuda = info_line(&out, "cuda: ");
    assert!(
        cuda.contains("libtorch_cuda.so") && cuda.contains("device(s) visible"),
        "{cuda}"
    );
    let device = info_line(&out, "device: --device auto trains on ");
    if cuda.contains(" 0 device(s) visible") {
        assert!(device.ends_with(" cpu"), "{device}");
    }
}

/// The CUDA devices `learner info` says torch sees.
fn visible_cuda_devices() -> usize {
    let out = stdout(&learner(&["info"]));
    let line = info_line(&out, "cuda: ");
    let before = line.split(" device(s) visible").next().unwrap();
    before.rsplit(' ').next().unwrap().parse().unwrap()
}

#[test]
fn a_bad_device_value_exits_2_naming_it() {
    for sub in ["local", "serve"] {
        for value in ["gpu", "cuda:x", "cuda:"] {
            let o = learner(&[sub, "--device", value, "--total-steps", "1"]);
            assert_eq!(o.status.code(), Some(2), "{sub} {value}: {}", stderr(&o));
            let err = stderr(&o);
            assert!(
                err.contains(&format!("'{value}'")) && err.contains("--device"),
                "{err}"
            );
        }
    }
}

#[test]
fn a_cuda_device_this_machine_lacks_exits_2_naming_it() {
    let visible = visible_cuda_devices();
    let dir = std::env::temp_dir().join(format!("dialnav-cli-device-{}", std::process::id()));
    let dir = dir.to_str().unwrap();
    let missing = format!("cuda:{visible}");
    let mut cases = vec![(
        vec!["local", "--total-steps", "4096", "--run-dir", dir],
        missing.clone(),
    )];
    if visible == 0 {
        cases.push((
            vec!["local", "--total-steps", "4096", "--run-dir", dir],
            "cuda".into(),
        ));
        cases.push((
            vec!["serve", "--listen", "127.0.0.1:0", "--run-dir", dir],
            "cuda".into(),
        ));
    }
    for (args, device) in cases {
        let o = learner(&[args.as_slice(), &["--device", &device]].concat());
        assert_eq!(o.status.code(), Some(2), "{device}: {}", stderr(&o));
        let err = stderr(&o);
        let expected = if visible == 0 {
            format!(
                "error: option --device: {device} requested but no CUDA device is visible (torch sees 0)"
            )
        } else {
            format!("error: option --device: {device} requested but torch sees only {visible}")
        };
        assert!(err.starts_with(&expected), "{err}");
        assert!(!err.contains("panicked"), "{err}");
        assert!(
            stdout(&o).is_empty(),
            "nothing starts before the device is resolved: {}",
            stdout(&o)
        );
    }
    assert!(
        !Path::new(dir).exists(),
        "no run directory for a refused device"
    );
}

/// The easy training variant (learner/tests/data) with few evaluation episodes.
fn easy_config() -> (PathBuf, PathBuf) {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let text = std::fs::read_to_string(data.join("easy.toml"))
        .unwrap()
        .replace("eval_episodes = 100", "eval_episodes = 5");
    (
        temp_file("easy_short.toml", &text),
        data.join("two_rooms.toml"),
    )
}

fn train_on(device: &str, name: &str) -> PathBuf {
    train_seeded(device, name, 0)
}

/// A 1,024-step run of the easy config on the two-room domain, on `device`,
/// with training seed `seed`.
fn train_seeded(device: &str, name: &str, seed: u64) -> PathBuf {
    let (config, domain) = easy_config();
    let seed = seed.to_string();
    let dir = std::env::temp_dir().join(format!("dialnav-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let o = learner(&[
        "local",
        "--config",
        config.to_str().unwrap(),
        "--domain",
        domain.to_str().unwrap(),
        "--total-steps",
        "1024",
        "--seed",
        &seed,
        "--device",
        device,
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "--device {device}: {}", stderr(&o));
    let out = stdout(&o);
    let summary: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(summary["env_steps"], 1024, "{out}");
    dir
}

#[test]
fn device_cpu_trains_and_auto_without_a_gpu_trains_the_same_run() {
    let cpu = train_on("cpu", "device-cpu");
    for file in ["model.safetensors", "optimizer.safetensors"] {
        assert!(cpu.join("last").join(file).exists(), "{file}");
    }
    if visible_cuda_devices() > 0 {
        let _ = std::fs::remove_dir_all(&cpu);
        return; // auto picks the GPU there: not the same arithmetic
    }
    let auto = train_on("auto", "device-auto");
    for file in ["model.safetensors", "optimizer.safetensors", "state.json"] {
        let read = |dir: &Path| std::fs::read(dir.join("last").join(file)).unwrap();
        // state.json holds wall-clock seconds: compare everything else.
        if file == "state.json" {
            let strip = |dir: &Path| {
                let mut v: serde_json::Value = serde_json::from_slice(&read(dir)).unwrap();
                v["wall_seconds"] = serde_json::Value::Null;
                v
            };
            assert_eq!(strip(&cpu), strip(&auto), "{file}");
        } else {
            assert!(
                read(&cpu) == read(&auto),
                "{file} differs between cpu and auto"
            );
        }
    }
    for dir in [cpu, auto] {
        let _ = std::fs::remove_dir_all(dir);
    }
}

/// `--resume auto`: a fresh run in an empty directory, the run continued
/// where it holds a checkpoint (also when only `last.prev/` is left, as
/// after a crash between a save's renames), and a directory with a run's
/// files but no checkpoint refused (exit 2, naming it and what it holds),
/// with nothing in it touched.
#[test]
fn resume_auto_starts_fresh_continues_and_refuses_logs_without_a_checkpoint() {
    let (config, domain) = easy_config();
    let dir = std::env::temp_dir().join(format!("dialnav-cli-auto-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run = |steps: &str| {
        learner(&[
            "local",
            "--resume",
            "auto",
            "--config",
            config.to_str().unwrap(),
            "--domain",
            domain.to_str().unwrap(),
            "--total-steps",
            steps,
            "--run-dir",
            dir.to_str().unwrap(),
        ])
    };
    let env_steps = |o: &Output| {
        assert!(o.status.success(), "{}", stderr(o));
        let summary: serde_json::Value =
            serde_json::from_str(stdout(o).lines().last().unwrap()).unwrap();
        summary["env_steps"].as_u64().unwrap()
    };
    let logged = || {
        std::fs::read_to_string(dir.join("updates.jsonl"))
            .unwrap()
            .lines()
            .count()
    };
    assert_eq!(env_steps(&run("512")), 512, "fresh in an absent directory");
    let first = logged();
    assert_eq!(env_steps(&run("1024")), 1024, "continued from last/");
    assert_eq!(logged(), 2 * first, "the log goes on, nothing started over");
    // A crash between the renames of a save: only last.prev/ is left.
    let _ = std::fs::remove_dir_all(dir.join("last.prev"));
    std::fs::rename(dir.join("last"), dir.join("last.prev")).unwrap();
    assert_eq!(env_steps(&run("1536")), 1536, "continued from last.prev/");
    assert_eq!(logged(), 3 * first);

    // Logs without a checkpoint: refused, untouched.
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("updates.jsonl"), "{\"env_steps\":512}\n").unwrap();
    let o = run("512");
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let text = stderr(&o);
    for part in [
        "--resume",
        &dir.display().to_string(),
        "updates.jsonl",
        "--overwrite",
    ] {
        assert!(text.contains(part), "no `{part}` in: {text}");
    }
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["updates.jsonl"], "a refused start writes nothing");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--version` names the git commit the binary was built from (in a
/// checkout, when the build was not told another: `proto/build.rs`).
#[test]
fn version_names_the_git_revision() {
    let o = learner(&["--version"]);
    assert!(o.status.success());
    let text = stdout(&o);
    assert!(
        text.starts_with(&format!("learner {} (revision ", env!("CARGO_PKG_VERSION"))),
        "{text}"
    );
    let head = Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output();
    match head {
        Ok(h) if h.status.success() && std::env::var_os("DIALNAV_GIT_REVISION").is_none() => {
            let head = String::from_utf8_lossy(&h.stdout).trim().to_owned();
            assert!(
                text.contains(&format!("(revision {head})")),
                "{text} vs HEAD {head}"
            );
        }
        _ => {
            eprintln!("not in a git checkout (or DIALNAV_GIT_REVISION set): revision not compared")
        }
    }
}

/// The binary runs on jemalloc with its compiled-in options
/// (learner/src/allocator.rs); an operator's `MALLOC_CONF` adds to them.
#[cfg(feature = "jemalloc")]
#[test]
fn learner_runs_on_jemalloc_with_purging_off() {
    let o = Command::new(env!("CARGO_BIN_EXE_learner"))
        .arg("info")
        .env("MALLOC_CONF", "stats_print:true")
        .output()
        .expect("learner runs");
    assert!(o.status.success(), "{}", stderr(&o));
    // jemalloc prints its statistics, options included, at exit.
    let stats = format!("{}{}", stdout(&o), stderr(&o));
    for option in [
        "opt.oversize_threshold: 0",
        "opt.dirty_decay_ms: -1",
        "opt.muzzy_decay_ms: -1",
    ] {
        assert!(
            stats.contains(option),
            "no {option:?} in jemalloc's statistics"
        );
    }
}

/// `houses generate` writes a domain `--domain` reads (A = E + 2N + 2 said
/// and used), the same file for the same seed; counts past the limits exit
/// 2 naming the option, and write nothing.
#[test]
fn houses_generate_writes_a_loadable_domain_the_same_for_the_same_seed() {
    let dir = std::env::temp_dir().join(format!("dialnav-cli-houses-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let generate = |name: &str, seed: &str| {
        let path = dir.join(name);
        let o = learner(&[
            "houses",
            "generate",
            "--rooms",
            "6",
            "--houses",
            "4",
            "--topology",
            "random",
            "--seed",
            seed,
            "--out",
            path.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(
            stdout(&o).contains("6 rooms, 24 entities, 38 actions"),
            "{}",
            stdout(&o)
        );
        std::fs::read_to_string(path).unwrap()
    };
    let a = generate("a.toml", "5");
    assert_eq!(a, generate("b.toml", "5"));
    assert_ne!(a, generate("c.toml", "6"));
    let o = learner(&[
        "eval",
        "--policy",
        "rd-sr",
        "--episodes",
        "20",
        "--json",
        "--domain",
        dir.join("a.toml").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = dir.join("too_big.toml");
    let o = learner(&[
        "houses",
        "generate",
        "--rooms",
        "20",
        "--topology",
        "line",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("--slots") && stderr(&o).contains("80 entities"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--eval-houses`: training plays the other houses (the run's config says
/// which), the evaluations the held-out ones; a house the domain lacks
/// exits 2 naming `train.eval_houses`.
#[test]
fn eval_houses_are_held_out_of_training_and_named_in_the_config() {
    let dir = std::env::temp_dir().join(format!("dialnav-cli-heldout-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (config, _) = easy_config();
    let run = |houses: &str| {
        learner(&[
            "local",
            "--config",
            config.to_str().unwrap(),
            "--total-steps",
            "512",
            "--eval-houses",
            houses,
            "--run-dir",
            dir.to_str().unwrap(),
        ])
    };
    let o = run("nowhere-01");
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("train.eval_houses") && stderr(&o).contains("nowhere-01"),
        "{}",
        stderr(&o)
    );
    let o = run("maple-01,birch-02");
    assert!(o.status.success(), "{}", stderr(&o));
    let written: toml::Table =
        toml::from_str(&std::fs::read_to_string(dir.join("config.toml")).unwrap()).unwrap();
    let list = |section: &str, key: &str| -> Vec<String> {
        written[section][key]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_owned())
            .collect()
    };
    assert_eq!(list("train", "eval_houses"), ["maple-01", "birch-02"]);
    let trained = list("env", "houses");
    assert_eq!(trained.len(), 8, "{trained:?}");
    assert!(!trained.iter().any(|h| h == "maple-01" || h == "birch-02"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `sweep`: the checkpoint and the three rule baselines at every value,
/// as JSON, CSV and SVG; a value out of the field's range exits 2 naming
/// the field, before anything is written.
#[test]
fn sweep_evaluates_every_method_at_every_value() {
    let run = train_on("cpu", "sweep");
    let out = run.join("sweep");
    let o = learner(&[
        "sweep",
        "--checkpoint",
        run.join("last").to_str().unwrap(),
        "--param",
        "p_hear_same_room",
        "--values",
        "0.6,1.0",
        "--episodes",
        "10",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let sweep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sweep.json")).unwrap()).unwrap();
    assert_eq!(sweep["param"], "p_hear_same_room");
    let points = sweep["points"].as_array().unwrap();
    assert_eq!(points.len(), 2);
    for p in points {
        let policies: Vec<&str> = p["reports"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["policy"].as_str().unwrap())
            .collect();
        assert_eq!(policies, ["joint", "random", "rd-el", "rd-sr"]);
    }
    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 2 * 4, "{csv}");
    assert!(
        std::fs::read_to_string(out.join("sweep.svg"))
            .unwrap()
            .contains("<svg")
    );
    let bad = run.join("sweep-bad");
    let o = learner(&[
        "sweep",
        "--checkpoint",
        run.join("last").to_str().unwrap(),
        "--param",
        "p_user_wander",
        "--values",
        "0.1,1.5",
        "--out",
        bad.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("p_user_wander") && stderr(&o).contains("1.5"),
        "{}",
        stderr(&o)
    );
    assert!(!bad.exists());
    let _ = std::fs::remove_dir_all(&run);
}

/// An evaluation episode that starts with the user beside the robot.
fn episode_with_the_user_beside_the_robot() -> u64 {
    let sim = dialnav_common::env::sim::Sim::paper();
    (0..100)
        .find(|&i| {
            let s = sim.new_state(dialnav_common::env::seeds::eval_episode_seed(0, i));
            s.user_room() == s.robot_room()
        })
        .unwrap()
}

fn play(args: &[&str], input: &str) -> Output {
    use std::io::Write as _;
    let mut child = Command::new(env!("CARGO_BIN_EXE_learner"))
        .arg("play")
        .args(args)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    child.wait_with_output().unwrap()
}

/// `learner play` through stdin: a whole episode as a person who says yes
/// and follows (a bad line gets a hint and the question again), `q` quits,
/// the end of the input quits, a bad `--house` exits 2 naming it.
#[test]
fn play_plays_an_episode_through_stdin_and_q_quits() {
    let seed = episode_with_the_user_beside_the_robot().to_string();
    let input = format!("perhaps\n{}", "y\nf\n".repeat(200));
    let o = play(&["--policy", "rd-el", "--seed", &seed], &input);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("Your requirements"), "{text}");
    assert!(text.contains("? type"), "no hint after a bad line: {text}");
    assert!(
        text.contains("The robot reported") || text.contains("did not report"),
        "{text}"
    );
    assert!(text.contains("Return: "), "{text}");

    for input in ["q\n", ""] {
        let o = play(&["--policy", "rd-sr"], input);
        assert!(o.status.success(), "{input:?}: {}", stderr(&o));
        assert!(stdout(&o).contains("You quit."), "{input:?}");
    }
    let o = play(&["--policy", "rd-el", "--house", "nowhere"], "");
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--house"), "{}", stderr(&o));
    let o = play(&[], "");
    assert_eq!(
        o.status.code(),
        Some(2),
        "neither --checkpoint nor --policy"
    );
}

/// `--preset fast` trains with the settings it names, for its own budget
/// unless `--total-steps` says otherwise.
#[test]
fn preset_fast_trains_with_its_settings() {
    let (_, domain) = easy_config();
    let dir = std::env::temp_dir().join(format!("dialnav-cli-fast-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let o = learner(&[
        "local",
        "--preset",
        "fast",
        "--domain",
        domain.to_str().unwrap(),
        "--total-steps",
        "2048",
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    let summary: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(
        summary["env_steps"], 2048,
        "16 environments × 128 steps: {out}"
    );
    assert_eq!(summary["updates"], 1, "{out}");
    let config: toml::Table = std::fs::read_to_string(dir.join("config.toml"))
        .unwrap()
        .parse()
        .unwrap();
    let ppo = &config["ppo"];
    assert_eq!(ppo["num_envs"].as_integer(), Some(16));
    assert_eq!(ppo["minibatch_size"].as_integer(), Some(512));
    assert_eq!(ppo["bptt_steps"].as_integer(), Some(32));
    assert_eq!(ppo["n_epochs"].as_integer(), Some(5));
    assert_eq!(config["policy"]["hidden"].as_integer(), Some(128));
    assert_eq!(ppo["gamma"].as_float(), Some(0.999));
    assert_eq!(ppo["gae_lambda"].as_float(), Some(0.9));
    assert_eq!(ppo["target_kl"].as_float(), Some(0.02));
    assert_eq!(ppo["ent_coef"].as_float(), Some(0.01));
    assert_eq!(ppo["ent_schedule"].as_str(), Some("linear"));
    assert_eq!(ppo["lr_schedule"].as_str(), Some("constant"));
    assert_eq!(config["train"]["total_steps"].as_integer(), Some(2048));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `eval --threads` sets torch's threads for a learned policy; the rule
/// policies' evaluation is the same with it, and 0 or 257 exit 2 naming it.
#[test]
fn eval_threads_is_checked() {
    let plain = learner(&["eval", "--policy", "rd-el", "--episodes", "50", "--json"]);
    let one = learner(&[
        "eval",
        "--policy",
        "rd-el",
        "--episodes",
        "50",
        "--json",
        "--threads",
        "1",
    ]);
    assert!(
        plain.status.success() && one.status.success(),
        "{}",
        stderr(&one)
    );
    assert_eq!(stdout(&plain), stdout(&one));
    for bad in ["0", "257"] {
        let o = learner(&["eval", "--policy", "rd-el", "--threads", bad]);
        assert_eq!(o.status.code(), Some(2), "{bad}");
        assert!(stderr(&o).contains("--threads"), "{}", stderr(&o));
    }
}
