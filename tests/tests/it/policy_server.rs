//! `learner serve-policy` (`dialnav.v1.Policy`): the evaluation played
//! through the server is the checkpoint's own, episode for episode, for
//! both methods; its metrics count what it did; SIGTERM ends it with exit 0.
//! In process (`serve_policy` on port 0): bad requests get the code and the
//! field, the session cap answers RESOURCE_EXHAUSTED, idle sessions expire,
//! concurrent sessions get the actions they get alone.

use crate::support::procs;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use dialnav_common::agent::model_agent::ModelAgent;
use dialnav_common::agent::policy::{ActorCritic, PolicyConfig};
use dialnav_common::env::eval::Agent;
use dialnav_common::env::input::{InputKind, RunShape};
use dialnav_common::env::seeds::eval_episode_seed;
use dialnav_common::env::sim::Sim;
use dialnav_common::env::tracker::Tracker;
use dialnav_learner::net::Listeners;
use dialnav_learner::policies::Method;
use dialnav_learner::policy_server::{PolicyServerOptions, ServedPolicy, serve_policy};
use dialnav_proto::pb;
use dialnav_proto::pb::policy_client::PolicyClient;
use dialnav_tests::workspace_root;
use procs::{Proc, bin, metric, policy_stubs, serialized, temp_dir, test_python, trained};
use tch::Device;
use tonic::Code;

fn eval(args: &[&str], episodes_out: &Path) -> String {
    let o = Command::new(bin("learner"))
        .args(["eval", "--episodes", "40", "--json", "--episodes-out"])
        .arg(episodes_out)
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "eval {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

#[test]
fn eval_through_the_server_is_the_checkpoints_evaluation_episode_for_episode() {
    let _one = serialized();
    let dir = temp_dir("policy-server");
    for method in ["joint", "dp-p"] {
        let checkpoint = trained(method, &dir);
        let ckpt = checkpoint.to_str().unwrap().to_owned();
        let mut server = Proc::spawn(
            &bin("learner"),
            &[
                "serve-policy".into(),
                "--checkpoint".into(),
                ckpt.clone(),
                "--listen".into(),
                "127.0.0.1:0".into(),
                "--metrics-listen".into(),
                "127.0.0.1:0".into(),
            ],
            &dir.join(format!("serve-policy-{method}.log")),
        );
        let grpc = server.line("listening on ", Duration::from_secs(60))["listening on ".len()..]
            .to_owned();
        let metrics = server
            .line("metrics on http://", Duration::from_secs(10))
            .trim_start_matches("metrics on http://")
            .trim_end_matches("/metrics")
            .to_owned();
        let local_file = dir.join(format!("{method}-local.jsonl"));
        let remote_file = dir.join(format!("{method}-remote.jsonl"));
        let local = eval(&["--policy", method, "--checkpoint", &ckpt], &local_file);
        let url = format!("http://{grpc}");
        let remote = eval(&["--policy", method, "--policy-server", &url], &remote_file);
        assert_eq!(local, remote, "{method}: the printed evaluation");
        let (a, b) = (
            std::fs::read_to_string(&local_file).unwrap(),
            std::fs::read_to_string(&remote_file).unwrap(),
        );
        assert_eq!(a.lines().count(), 40);
        assert_eq!(a, b, "{method}: episode by episode");

        // One Act per step of every episode, one session per episode, all closed.
        let steps: f64 = a
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["length"]
                    .as_f64()
                    .unwrap()
            })
            .sum();
        assert_eq!(
            metric(&metrics, "dialnav_policy_acts_total"),
            Some(steps),
            "{method}"
        );
        assert_eq!(
            metric(&metrics, "dialnav_policy_sessions_opened_total"),
            Some(40.0)
        );
        assert_eq!(metric(&metrics, "dialnav_policy_open_sessions"), Some(0.0));
        assert_eq!(
            metric(&metrics, "dialnav_policy_act_seconds_count"),
            Some(steps)
        );

        // A policy of the other method, or another domain: refused, exit 2.
        let other = if method == "joint" { "dp-p" } else { "joint" };
        let o = Command::new(bin("learner"))
            .args(["eval", "--policy", other, "--policy-server", &url])
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{method} served, {other} asked");
        assert!(
            String::from_utf8_lossy(&o.stderr).contains("--policy-server"),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );

        server.signal("TERM");
        let status = server.wait(Duration::from_secs(30));
        assert!(
            status.is_some_and(|s| s.success()),
            "exit after SIGTERM: {status:?}"
        );
    }
    // Nothing listens: a clear error, exit 1.
    let o = Command::new(bin("learner"))
        .args([
            "eval",
            "--policy",
            "joint",
            "--policy-server",
            "http://127.0.0.1:9",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("policy server http://127.0.0.1:9"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn model(sim: &Sim, kind: InputKind, seed: u64) -> ActorCritic {
    let shape = RunShape::new(kind, sim);
    ActorCritic::new_seeded(
        &PolicyConfig::default(),
        shape.input_dim,
        shape.num_actions,
        Device::Cpu,
        seed,
    )
}

type Client = PolicyClient<tonic::transport::Channel>;

/// A server of a fresh joint model on port 0, its client, and its stop.
async fn start(
    model: ActorCritic,
    options: PolicyServerOptions,
) -> (
    Client,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<()>,
) {
    let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = grpc.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(async move {
        serve_policy(
            Listeners {
                grpc,
                metrics: None,
            },
            ServedPolicy {
                method: Method::Joint,
                sim: Sim::paper(),
                model,
            },
            options,
            async {
                let _ = stopped.await;
            },
        )
        .await
        .unwrap();
    });
    let client = PolicyClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    (client, stop, task)
}

fn open(house: &str) -> pb::OpenSessionRequest {
    pb::OpenSessionRequest {
        house: house.into(),
        robot_room: String::new(),
        sample: false,
        sample_seed: 0,
    }
}

fn act(id: &str, room: &str, feedback: pb::Feedback) -> pb::ActRequest {
    pb::ActRequest {
        session_id: id.into(),
        perception: Some(pb::Perception {
            robot_room: room.into(),
            user_present: true,
            feedback: feedback as i32,
        }),
    }
}

#[tokio::test]
async fn bad_requests_the_cap_and_the_ttl_get_their_codes() {
    let sim = Sim::paper();
    let d = sim.domain().clone();
    let house = d.houses[0].name.clone();
    let entrance = d.rooms[d.entrance.index()].clone();
    let (mut c, stop, task) = start(
        model(&sim, InputKind::Joint, 1),
        PolicyServerOptions {
            max_sessions: 2,
            session_ttl: Duration::from_millis(400),
            ..PolicyServerOptions::default()
        },
    )
    .await;
    let info = c
        .describe(pb::DescribeRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.method, "joint");
    assert_eq!(info.rooms, d.rooms);
    assert_eq!(info.num_actions as usize, sim.actions().len());

    let e = c.open_session(open("no-such-house")).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("OpenSessionRequest.house"), "{e:?}");

    let id = c
        .open_session(open(&house))
        .await
        .unwrap()
        .into_inner()
        .session_id;
    let e = c
        .act(act(&id, "attic", pb::Feedback::None))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("Perception.robot_room"), "{e:?}");
    let e = c
        .act(act(&id, &entrance, pb::Feedback::Unspecified))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("Perception.feedback"), "{e:?}");
    let e = c
        .act(act("0123", &entrance, pb::Feedback::None))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);

    let reply = c
        .act(act(&id, &entrance, pb::Feedback::None))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reply.turn, 0);
    assert!(reply.dialog_act.starts_with(&reply.intent), "{reply:?}");

    // The cap: two open, a third refused until one closes.
    let second = c
        .open_session(open(&house))
        .await
        .unwrap()
        .into_inner()
        .session_id;
    let e = c.open_session(open(&house)).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    c.close_session(pb::CloseSessionRequest {
        session_id: second.clone(),
    })
    .await
    .unwrap();
    let e = c
        .close_session(pb::CloseSessionRequest { session_id: second })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);

    // The TTL: idle past 400 ms, the session is gone.
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let e = c
        .act(act(&id, &entrance, pb::Feedback::None))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");
    assert!(c.open_session(open(&house)).await.is_ok());
    assert!(
        c.open_session(open(&house)).await.is_ok(),
        "the expired session freed its place"
    );

    let _ = stop.send(());
    tokio::time::timeout(Duration::from_secs(10), task)
        .await
        .expect("the server stops")
        .unwrap();
}

/// Eight sessions playing eight evaluation episodes at once, every turn
/// sent concurrently (so the server batches them): each gets the actions a
/// `ModelAgent` takes alone on its episode.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_sessions_get_the_actions_each_gets_alone() {
    let sim = Sim::paper();
    let d = sim.domain().clone();
    let m = model(&sim, InputKind::Joint, 7);
    let (c, stop, task) = start(m.cpu_copy(), PolicyServerOptions::default()).await;
    let mut handles = Vec::new();
    for i in 0..8u64 {
        let mut c = c.clone();
        let sim = sim.clone();
        let d = d.clone();
        let mut agent = ModelAgent::new(m.cpu_copy(), &sim, InputKind::Joint, true);
        handles.push(tokio::spawn(async move {
            let seed = eval_episode_seed(0, i);
            let mut state = sim.new_state(seed);
            let mut obs = sim.reset(&mut state, seed);
            agent.begin(&obs, state.house(), seed);
            let mut tracker = Tracker::new(d.num_entities());
            let id = c
                .open_session(open(&d.house(state.house()).name))
                .await
                .unwrap()
                .into_inner()
                .session_id;
            let mut informs = 0;
            loop {
                let fb = match obs.feedback {
                    dialnav_common::env::act::Feedback::None => pb::Feedback::None,
                    dialnav_common::env::act::Feedback::Positive => pb::Feedback::Positive,
                    dialnav_common::env::act::Feedback::Negative => pb::Feedback::Negative,
                };
                let mut req = act(&id, d.room_name(obs.robot_room), fb);
                req.perception.as_mut().unwrap().user_present = obs.user_present;
                let reply = c.act(req).await.unwrap().into_inner();
                let expected = agent.act(&obs, &tracker);
                assert_eq!(
                    reply.action_index as usize,
                    sim.actions().encode(expected),
                    "episode {i} step {}",
                    obs.t
                );
                let step = sim.step(&mut state, expected);
                tracker.update(expected, step.observation.feedback);
                obs = step.observation;
                assert_eq!(reply.session_over, step.done(), "episode {i}");
                informs += usize::from(reply.intent == "inform");
                if step.done() {
                    return informs;
                }
            }
        }));
    }
    let mut informs = 0;
    for h in handles {
        informs += h.await.unwrap();
    }
    // The comparison covered the tracker's input (it changes only on informs).
    assert!(informs > 0, "no session informed");
    let _ = stop.send(());
    tokio::time::timeout(Duration::from_secs(10), task)
        .await
        .expect("the server stops")
        .unwrap();
}

/// The README's Python client (`examples/python/`: stubs generated from
/// the proto by grpcio-tools) plays one session to its end against a served
/// checkpoint: consecutive turns from 0, the last one over, every turn an
/// `Act` the server counted, the session closed.
#[test]
fn the_python_client_plays_a_session_to_its_end() {
    let Some(python) = test_python() else {
        return;
    };
    let _one = serialized();
    let dir = temp_dir("policy-python");
    let checkpoint = trained("joint", &dir);
    let root = workspace_root();
    let stubs = policy_stubs(&python, &dir);
    let server = Proc::spawn(
        &bin("learner"),
        &[
            "serve-policy".into(),
            "--checkpoint".into(),
            checkpoint.to_str().unwrap().into(),
            "--listen".into(),
            "127.0.0.1:0".into(),
            "--metrics-listen".into(),
            "127.0.0.1:0".into(),
        ],
        &dir.join("serve-policy.log"),
    );
    let grpc =
        server.line("listening on ", Duration::from_secs(60))["listening on ".len()..].to_owned();
    let metrics = server
        .line("metrics on http://", Duration::from_secs(10))
        .trim_start_matches("metrics on http://")
        .trim_end_matches("/metrics")
        .to_owned();
    let o = Command::new(&python)
        .arg(root.join("examples/python/policy_client.py"))
        .args(["--server", &grpc])
        .env("DIALNAV_POLICY_STUBS", &stubs)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let turns: Vec<serde_json::Value> = String::from_utf8(o.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(!turns.is_empty() && turns.len() <= 50, "{turns:?}");
    for (i, t) in turns.iter().enumerate() {
        assert_eq!(t["turn"], i, "{t}");
        assert_eq!(t["session_over"], i + 1 == turns.len(), "{t}");
        assert!(
            t["dialog_act"]
                .as_str()
                .unwrap()
                .starts_with(t["intent"].as_str().unwrap()),
            "{t}"
        );
    }
    assert_eq!(
        metric(&metrics, "dialnav_policy_acts_total"),
        Some(turns.len() as f64)
    );
    assert_eq!(metric(&metrics, "dialnav_policy_open_sessions"), Some(0.0));
    let _ = std::fs::remove_dir_all(&dir);
}
