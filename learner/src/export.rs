//! `learner export`'s core: a checkpoint's actor as an ONNX model
//! (`dialnav_proto::onnx`) and the sidecar JSON a robot needs to drive it
//! without dialnav — the method, what every input index means (ENV_SPEC §6)
//! for the checkpoint's domain, the action table in the paper's act format,
//! DP+P's planner rule, the domain's digest, the checkpoint's env step and
//! the exporting build — and, on request, a trace of evaluation episodes
//! (every decision's input and logits) that a runtime must reproduce.

use std::path::{Path, PathBuf};

use dialnav_common::agent::model_agent::{Decision, ModelAgent};
use dialnav_common::agent::policy::ActorCritic;
use dialnav_common::env::act::{Act, Action, ActionSpace};
use dialnav_common::env::domain::Domain;
use dialnav_common::env::eval::evaluate;
use dialnav_common::env::ids::{EntityId, HouseId};
use dialnav_common::env::input::{InputFeature, InputKind, InputLayout};
use dialnav_common::env::sim::Sim;
use dialnav_common::env::tracker::EntityState;
use dialnav_proto::build_info;
use dialnav_proto::onnx::{self, ModelInfo, Opset};
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::policies::Method;
use crate::run::checkpoint::Checkpoint;
use crate::run::error::{Input, LearnerError, write_err};
use crate::run::learned::load_opened;

/// The sidecar's format version.
pub const SIDECAR_FORMAT: u32 = 1;

/// The evaluation set a trace plays (the one results are reported on).
pub const TRACE_EVAL_SET: u64 = 1;

/// What `learner export` wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Exported {
    /// The ONNX model.
    pub model: PathBuf,
    /// The sidecar JSON (`FILE.json` beside `FILE.onnx`).
    pub sidecar: PathBuf,
    /// The trace of evaluation episodes (`FILE.trace.jsonl`), if asked for.
    pub trace: Option<PathBuf>,
    /// The checkpoint's method.
    pub method: Method,
    /// The checkpoint's env steps.
    pub env_steps: u64,
}

/// The sidecar and trace paths of a model written to `out`: `out` with the
/// extension `json`, and `trace.jsonl`.
pub fn sidecar_paths(out: &Path) -> (PathBuf, PathBuf) {
    (
        out.with_extension("json"),
        out.with_extension("trace.jsonl"),
    )
}

/// Exports the actor of the checkpoint in `checkpoint` to `out` (ONNX, opset
/// `opset`) with its sidecar; with `trace_episodes` > 0, also the trace of
/// that many episodes of evaluation set 1 played by the checkpoint's
/// arg-max policy.
pub fn export(
    checkpoint: &Path,
    out: &Path,
    opset: Opset,
    trace_episodes: usize,
) -> Result<Exported, LearnerError> {
    let opened = Checkpoint::open(checkpoint)?;
    let state = opened.read_state()?;
    let (config, domain_text, sim, model) = load_opened(&opened)?;
    let (sidecar_path, trace_path) = sidecar_paths(out);
    let method = config.train.method;
    let kind = method.input_kind();
    let layout = InputLayout::new(kind, sim.actions(), sim.config().max_steps);
    let revision = build_info::REVISION;
    let info = ModelInfo {
        producer_version: format!("{} (revision {revision})", build_info::VERSION),
        doc: format!(
            "dialnav {} policy (the actor network), {} env steps; the sidecar {} says what \
             every input index and output means",
            method.name(),
            state.env_steps,
            sidecar_path
                .file_name()
                .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
        ),
        metadata: vec![
            ("dialnav.method".into(), method.name().into()),
            ("dialnav.env_steps".into(), state.env_steps.to_string()),
            ("dialnav.revision".into(), revision.into()),
        ],
    };
    let graph = onnx::actor_model(
        &model.to_flat(),
        &config.policy,
        model.input_dim(),
        model.num_actions(),
        opset,
        &info,
    )
    .map_err(|e| LearnerError::Invalid {
        input: Input::Checkpoint,
        message: format!("{}: {e}", checkpoint.display()),
    })?;
    let actions = action_table(sim.domain());
    let sidecar = Sidecar {
        format: SIDECAR_FORMAT,
        model: out
            .file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
        method: method.name(),
        opset: opset.version(),
        hidden: config.policy.hidden,
        input_dim: layout.dim,
        num_outputs: model.num_actions(),
        checkpoint: CheckpointInfo {
            dir: opened.dir().display().to_string(),
            env_steps: state.env_steps,
            updates: state.updates,
        },
        dialnav_version: build_info::VERSION,
        revision,
        domain: DomainInfo::of(sim.domain(), &domain_text),
        max_steps: sim.config().max_steps,
        input: (0..layout.dim)
            .map(|i| InputIndex::of(sim.domain(), i, layout.feature(i).expect("below dim")))
            .collect(),
        outputs: output_table(sim.domain(), kind, &actions),
        actions,
        turn: TURN,
        planner: (kind == InputKind::DpP).then_some(PLANNER),
    };
    std::fs::write(out, onnx::to_bytes(&graph)).map_err(write_err(out))?;
    let mut json = serde_json::to_string_pretty(&sidecar).expect("the sidecar serializes");
    json.push('\n');
    std::fs::write(&sidecar_path, json).map_err(write_err(&sidecar_path))?;
    let trace = if trace_episodes > 0 {
        write_trace(&trace_path, &sim, kind, model, trace_episodes)?;
        Some(trace_path)
    } else {
        None
    };
    Ok(Exported {
        model: out.to_path_buf(),
        sidecar: sidecar_path,
        trace,
        method,
        env_steps: state.env_steps,
    })
}

/// One line per decision of `episodes` evaluation episodes: the episode's
/// number, whether the state is zero before it, the input, the logits and
/// the output taken (the arg-max).
fn write_trace(
    path: &Path,
    sim: &Sim,
    kind: InputKind,
    model: ActorCritic,
    episodes: usize,
) -> Result<(), LearnerError> {
    let mut agent = ModelAgent::new(model, sim, kind, true).recording();
    evaluate(sim, &mut agent, episodes, TRACE_EVAL_SET);
    let mut episode = 0usize;
    let mut text = String::new();
    for (k, d) in agent.take_decisions().into_iter().enumerate() {
        if d.start && k > 0 {
            episode += 1;
        }
        let Decision {
            start,
            input,
            logits,
            index,
        } = d;
        let line = TraceLine {
            episode,
            start,
            input,
            logits,
            output: index,
        };
        text.push_str(&serde_json::to_string(&line).expect("trace lines serialize"));
        text.push('\n');
    }
    std::fs::write(path, text).map_err(write_err(path))
}

#[derive(Serialize)]
struct TraceLine {
    episode: usize,
    start: bool,
    input: Vec<f32>,
    logits: Vec<f32>,
    output: usize,
}

/// How a turn runs, in words (the sidecar's `turn`).
const TURN: &str = "Each turn: update the tracker with the previous action and this turn's \
feedback (an inform answered positive or negative takes that state, the latest answer wins; an \
inform with no answer makes an unknown entity informed; other actions change nothing), encode \
the input as `input` lists (1 where the feature holds, 0 elsewhere; `time` is t / max_steps with \
t the turn's index from 0), run the model with the state the previous turn returned (zeros at \
an episode's first turn) and take the arg-max of the logits. The episode ends after `report` or \
after max_steps turns.";

/// DP+P's planner, in words (the sidecar's `planner`).
const PLANNER: &str = "DP+P's outputs are dialog decisions. A decision to inform about an \
entity in another room than the robot's is carried out first by the planner: guidance to that \
room once, then goto that room each turn until the robot is there or after 2N + 2 gotos, then \
the inform; the model is not run on those turns, but each action taken is the next input's \
previous action. A report, or an inform about the robot's own room, is carried out at once.";

#[derive(Serialize)]
struct Sidecar {
    format: u32,
    model: String,
    method: &'static str,
    opset: i64,
    hidden: i64,
    input_dim: usize,
    num_outputs: usize,
    checkpoint: CheckpointInfo,
    dialnav_version: &'static str,
    revision: &'static str,
    domain: DomainInfo,
    max_steps: u32,
    input: Vec<InputIndex>,
    actions: Vec<ActionEntry>,
    outputs: Vec<OutputEntry>,
    turn: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    planner: Option<&'static str>,
}

#[derive(Serialize)]
struct CheckpointInfo {
    dir: String,
    env_steps: u64,
    updates: u64,
}

#[derive(Serialize)]
struct DomainInfo {
    /// SHA-256 of the checkpoint's `domain.toml`, hex.
    sha256: String,
    rooms: Vec<String>,
    entrance: String,
    entities: Vec<EntityInfo>,
    houses: Vec<HouseInfo>,
}

#[derive(Serialize)]
struct EntityInfo {
    index: usize,
    room: String,
    slot: String,
}

#[derive(Serialize)]
struct HouseInfo {
    name: String,
    /// The house's value of each entity, by entity index.
    values: Vec<String>,
}

impl DomainInfo {
    fn of(domain: &Domain, text: &str) -> DomainInfo {
        let digest = Sha256::digest(text.as_bytes());
        DomainInfo {
            sha256: digest.iter().map(|b| format!("{b:02x}")).collect(),
            rooms: domain.rooms.clone(),
            entrance: domain.room_name(domain.entrance).to_owned(),
            entities: domain
                .entities
                .iter()
                .enumerate()
                .map(|(index, e)| EntityInfo {
                    index,
                    room: domain.room_name(e.room).to_owned(),
                    slot: e.slot.clone(),
                })
                .collect(),
            houses: (0..domain.houses.len())
                .map(|h| {
                    let h = HouseId::from_index(h);
                    HouseInfo {
                        name: domain.house(h).name.clone(),
                        values: (0..domain.num_entities())
                            .map(|e| domain.value_name(h, EntityId::from_index(e)).to_owned())
                            .collect(),
                    }
                })
                .collect(),
        }
    }
}

/// One input index: its block and the block's argument.
#[derive(Serialize)]
struct InputIndex {
    index: usize,
    /// `robot_room`, `user_present`, `user_room`, `tracker`, `feedback`,
    /// `previous_action` or `time`.
    feature: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    room: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    entity: Option<usize>,
    /// The tracker state (`unknown`, `informed`, `positive`, `negative`) or
    /// the feedback (`none`, `positive`, `negative`).
    #[serde(skip_serializing_if = "Option::is_none")]
    state: Option<&'static str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    action: Option<usize>,
}

impl InputIndex {
    fn of(domain: &Domain, index: usize, f: InputFeature) -> InputIndex {
        let mut i = InputIndex {
            index,
            feature: "",
            room: None,
            entity: None,
            state: None,
            action: None,
        };
        match f {
            InputFeature::RobotRoom(r) => {
                i.feature = "robot_room";
                i.room = Some(domain.room_name(r).to_owned());
            }
            InputFeature::UserPresent => i.feature = "user_present",
            InputFeature::UserRoom(r) => {
                i.feature = "user_room";
                i.room = Some(domain.room_name(r).to_owned());
            }
            InputFeature::Tracker(e, s) => {
                i.feature = "tracker";
                i.entity = Some(e.index());
                i.state = Some(match s {
                    EntityState::Unknown => "unknown",
                    EntityState::Informed => "informed",
                    EntityState::Positive => "positive",
                    EntityState::Negative => "negative",
                });
            }
            InputFeature::Feedback(b) => {
                i.feature = "feedback";
                i.state = Some(b.name());
            }
            InputFeature::PrevAction(a) => {
                i.feature = "previous_action";
                i.action = Some(ActionSpace::of(domain).encode(a));
            }
            InputFeature::Time => i.feature = "time",
        }
        i
    }
}

/// One environment action (ENV_SPEC §3's index order).
#[derive(Serialize)]
struct ActionEntry {
    index: usize,
    intent: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    room: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    slot: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    entity: Option<usize>,
    /// The act in the paper's format; an inform's value is the house's,
    /// `{value}` here (`domain.houses[h].values[entity]`).
    act: String,
}

fn action_table(domain: &Domain) -> Vec<ActionEntry> {
    let space = ActionSpace::of(domain);
    (0..space.len())
        .map(|index| {
            let action = space.decode(index).expect("below A");
            let act = action.act(domain, HouseId::from_index(0));
            let entity = match action {
                Action::Inform(e) => Some(e.index()),
                _ => None,
            };
            ActionEntry {
                index,
                intent: act.intent,
                room: act.domain.map(str::to_owned),
                slot: act.slot.map(str::to_owned),
                entity,
                act: Act {
                    value: entity.map(|_| "{value}"),
                    ..act
                }
                .to_string(),
            }
        })
        .collect()
}

/// One output of the model: an environment action (joint) or a dialog
/// decision (DP+P: inform entity e, or report).
#[derive(Serialize)]
struct OutputEntry {
    index: usize,
    /// The environment action it is (joint), or the decision's act (DP+P).
    action: usize,
    act: String,
}

fn output_table(domain: &Domain, kind: InputKind, table: &[ActionEntry]) -> Vec<OutputEntry> {
    let space = ActionSpace::of(domain);
    let indices: Vec<usize> = match kind {
        InputKind::Joint => (0..space.len()).collect(),
        InputKind::DpP => (0..domain.num_entities())
            .chain([space.encode(Action::Report)])
            .collect(),
    };
    indices
        .into_iter()
        .enumerate()
        .map(|(index, action)| OutputEntry {
            index,
            action,
            act: table[action].act.clone(),
        })
        .collect()
}
