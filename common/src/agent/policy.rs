//! The recurrent actor-critic of the paper (section VI-B), in tch: input →
//! Linear 64, tanh → Linear 64, tanh → LSTM 256 → head, as two networks of
//! the same architecture — an actor (logits over the method's actions) and a
//! critic (one value).
//!
//! Switches: `cell` (the LSTM, a GRU or minGRU) and its width `hidden`,
//! `lstm_first` (sb3-contrib's order: the cell on the input, then the MLP)
//! and `shared_lstm` (the critic reads the actor's recurrent features,
//! detached, as sb3-contrib does). Initialisation as sb3-contrib: orthogonal,
//! gain √2 for hidden layers, 0.01 for the policy head, 1.0 for the value
//! head, zero biases; the cell keeps PyTorch's default, uniform in ±1/√H.
//!
//! `Tensor` is not `Sync`: one thread owns a model. Weights travel between
//! threads as [`FlatWeights`].

use serde::{Deserialize, Serialize};
use tch::nn;

use crate::agent::sequence::{Cell, SequenceMethod, run_cell, starts_from_tensor};
use tch::{Device, Kind, Tensor};

/// Why weights do not fit a model.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WeightsError {
    /// Another number of tensors than the model has.
    #[error("{given} tensors given, the model has {expected}")]
    Count {
        /// Tensors given.
        given: usize,
        /// Tensors of the model.
        expected: usize,
    },
    /// A tensor name the model does not have.
    #[error("the model has no tensor `{name}`")]
    Unknown {
        /// The name given.
        name: String,
    },
    /// A tensor of another shape (or whose values do not fill its shape).
    #[error("tensor `{name}`: shape {given:?}, the model's is {expected:?}")]
    Shape {
        /// The tensor.
        name: String,
        /// The shape given.
        given: Vec<i64>,
        /// The model's.
        expected: Vec<i64>,
    },
}

/// The network's shape.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Width of both MLP layers (the paper: 64).
    pub mlp_hidden: i64,
    /// The recurrent cell: `lstm` (the paper), `gru` or `min-gru`.
    pub cell: Cell,
    /// Width of the recurrent cell (the paper: 256; older configs name it
    /// `lstm_hidden`).
    #[serde(alias = "lstm_hidden")]
    pub hidden: i64,
    /// sb3-contrib's order: the cell first, then the MLP (the paper: MLP first).
    pub lstm_first: bool,
    /// One recurrent body for actor and critic; the critic reads it detached.
    pub shared_lstm: bool,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            mlp_hidden: 64,
            cell: Cell::Lstm,
            hidden: 256,
            lstm_first: false,
            shared_lstm: false,
        }
    }
}

/// Why a policy config was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("policy config: field `{field}`: {message}")]
pub struct PolicyConfigError {
    /// The field.
    pub field: &'static str,
    /// What is wrong.
    pub message: String,
}

impl PolicyConfig {
    /// Checks the widths.
    pub fn validate(&self) -> Result<(), PolicyConfigError> {
        for (field, v) in [("mlp_hidden", self.mlp_hidden), ("hidden", self.hidden)] {
            if !(1..=4096).contains(&v) {
                return Err(PolicyConfigError {
                    field,
                    message: format!("{v} is not in 1..=4096"),
                });
            }
        }
        Ok(())
    }
}

/// One network body: the MLP and the recurrent cell, in either order.
#[derive(Debug)]
struct Body {
    l1: nn::Linear,
    l2: nn::Linear,
    cell: Cell,
    /// The cell's weights in aten's order and PyTorch's names (`l0`):
    /// weight_ih, weight_hh, bias_ih, bias_hh; minGRU's weight_ih, bias_ih.
    rnn: Vec<Tensor>,
    hidden: i64,
    lstm_first: bool,
}

fn orthogonal_linear(p: nn::Path<'_>, input: i64, output: i64, gain: f64) -> nn::Linear {
    nn::linear(
        p,
        input,
        output,
        nn::LinearConfig {
            ws_init: nn::Init::Orthogonal { gain },
            bs_init: Some(nn::Init::Const(0.0)),
            bias: true,
        },
    )
}

/// A one-layer cell's parameters under `p / NAME` (`lstm`, `gru`,
/// `min_gru`), PyTorch's default initialisation, uniform in ±1/√H.
fn cell_params(p: &nn::Path<'_>, cell: Cell, input: i64, hidden: i64) -> Vec<Tensor> {
    let k = 1.0 / (hidden as f64).sqrt();
    let u = nn::Init::Uniform { lo: -k, up: k };
    let rows = cell.gates() * hidden;
    let p = p / match cell {
        Cell::Lstm => "lstm",
        Cell::Gru => "gru",
        Cell::MinGru => "min_gru",
    };
    if cell.reads_state() {
        vec![
            p.var("weight_ih_l0", &[rows, input], u),
            p.var("weight_hh_l0", &[rows, hidden], u),
            p.var("bias_ih_l0", &[rows], u),
            p.var("bias_hh_l0", &[rows], u),
        ]
    } else {
        vec![
            p.var("weight_ih_l0", &[rows, input], u),
            p.var("bias_ih_l0", &[rows], u),
        ]
    }
}

impl Body {
    fn new(p: &nn::Path<'_>, input: i64, c: &PolicyConfig) -> Body {
        let gain = 2f64.sqrt();
        let (h, m) = (c.hidden, c.mlp_hidden);
        let (l1_in, cell_in) = if c.lstm_first { (h, input) } else { (input, m) };
        Body {
            l1: orthogonal_linear(p / "l1", l1_in, m, gain),
            l2: orthogonal_linear(p / "l2", m, m, gain),
            cell: c.cell,
            rnn: cell_params(p, c.cell, cell_in, h),
            hidden: h,
            lstm_first: c.lstm_first,
        }
    }

    fn zero_state(&self, batch: i64) -> nn::LSTMState {
        let z = Tensor::zeros([1, batch, self.hidden], (Kind::Float, self.rnn[0].device()));
        nn::LSTMState((z.shallow_clone(), z))
    }

    fn mlp(&self, x: &Tensor, kind: Kind) -> Tensor {
        linear(&linear(x, &self.l1, kind).tanh(), &self.l2, kind).tanh()
    }

    /// `x: [T, B, in]`, `starts: [T, B]` row-major, state `[1, B, H]` each;
    /// returns features `[T, B, out]` and, where the method gives it, the
    /// final state.
    fn seq(
        &self,
        x: &Tensor,
        starts: &[bool],
        state: &nn::LSTMState,
        method: SequenceMethod,
        kind: Kind,
    ) -> (Tensor, Option<nn::LSTMState>) {
        let x = cast(x, kind);
        let z = if self.lstm_first {
            x
        } else {
            self.mlp(&x, kind)
        };
        let params: Vec<Tensor> = self.rnn.iter().map(|p| cast(p, kind)).collect();
        let (out, last) = run_cell(
            self.cell,
            method,
            &params,
            &z,
            starts,
            &cast(&state.0.0, kind),
            &cast(&state.0.1, kind),
        );
        let out = if self.lstm_first {
            self.mlp(&out, kind)
        } else {
            out
        };
        let last =
            last.map(|(h, c)| nn::LSTMState((h.to_kind(Kind::Float), c.to_kind(Kind::Float))));
        (out, last)
    }
}

impl Body {
    /// A second handle on the same variables (gradients still reach them),
    /// for another thread to run this body on.
    fn handle(&self) -> Body {
        Body {
            l1: linear_handle(&self.l1),
            l2: linear_handle(&self.l2),
            cell: self.cell,
            rnn: self.rnn.iter().map(Tensor::shallow_clone).collect(),
            hidden: self.hidden,
            lstm_first: self.lstm_first,
        }
    }
}

/// A second handle on a linear layer's variables.
fn linear_handle(l: &nn::Linear) -> nn::Linear {
    nn::Linear {
        ws: l.ws.shallow_clone(),
        bs: l.bs.as_ref().map(Tensor::shallow_clone),
    }
}

/// One of the two networks — a body and its head — as a handle on the
/// model's own variables that another thread can own (`Send`): what runs
/// the actor's and the critic's passes of an update at the same time.
#[derive(Debug)]
struct Network {
    body: Body,
    head: nn::Linear,
    kind: Kind,
}

impl Network {
    /// The head's output `[T, B, out]` in f32 for sequences `x [T, B, in]`
    /// from `state`, and the final state where `method` gives it.
    fn forward(
        &self,
        x: &Tensor,
        starts: &[bool],
        state: &nn::LSTMState,
        method: SequenceMethod,
    ) -> (Tensor, Option<nn::LSTMState>) {
        let (features, last) = self.body.seq(x, starts, state, method, self.kind);
        (
            linear(&features, &self.head, self.kind).to_kind(Kind::Float),
            last,
        )
    }
}

/// The actor alone (its body and the policy head), on the model's variables.
#[derive(Debug)]
pub struct ActorNetwork(Network);

impl ActorNetwork {
    /// Action logits `[T, B, A]` for `obs [T, B, in]` with `starts` as in
    /// [`ActorCritic::forward_with`], from the actor's `state`; the final
    /// state where `method` gives it.
    pub fn logits(
        &self,
        obs: &Tensor,
        starts: &[bool],
        state: &nn::LSTMState,
        method: SequenceMethod,
    ) -> (Tensor, Option<nn::LSTMState>) {
        self.0.forward(obs, starts, state, method)
    }
}

/// The critic alone (its body and the value head), on the model's variables.
#[derive(Debug)]
pub struct CriticNetwork(Network);

impl CriticNetwork {
    /// Values `[T, B]` for `obs [T, B, in]` from the critic's `state`; the
    /// final state where `method` gives it.
    pub fn values(
        &self,
        obs: &Tensor,
        starts: &[bool],
        state: &nn::LSTMState,
        method: SequenceMethod,
    ) -> (Tensor, Option<nn::LSTMState>) {
        let (v, last) = self.0.forward(obs, starts, state, method);
        (v.squeeze_dim(-1), last)
    }
}

/// `t` in `kind` (a differentiable cast; none when already there).
fn cast(t: &Tensor, kind: Kind) -> Tensor {
    if t.kind() == kind {
        t.shallow_clone()
    } else {
        t.to_kind(kind)
    }
}

/// A linear layer computed in `kind` from its f32 master weights.
fn linear(x: &Tensor, l: &nn::Linear, kind: Kind) -> Tensor {
    x.linear(&cast(&l.ws, kind), l.bs.as_ref().map(|b| cast(b, kind)))
}

/// Per-environment recurrent state of actor and critic, `[1, B, H]` each.
#[derive(Debug)]
pub struct RecurrentState {
    /// The actor's (h, c).
    pub actor: nn::LSTMState,
    /// The critic's (h, c); unused with a shared LSTM.
    pub critic: nn::LSTMState,
}

impl RecurrentState {
    /// The whole batch's state as four flat `[B × H]` vectors (actor h, c,
    /// critic h, c).
    pub fn to_vecs(&self) -> [Vec<f32>; 4] {
        let v = |t: &Tensor| {
            Vec::<f32>::try_from(t.flatten(0, -1).to_kind(Kind::Float)).expect("f32 state")
        };
        [
            v(&self.actor.0.0),
            v(&self.actor.0.1),
            v(&self.critic.0.0),
            v(&self.critic.0.1),
        ]
    }

    /// Builds a state from `[B × H]` flat vectors (as `to_vecs` gives).
    pub fn from_vecs(v: &[Vec<f32>; 4], batch: i64, hidden: i64) -> RecurrentState {
        let t = |x: &Vec<f32>| Tensor::from_slice(x).view([1, batch, hidden]);
        RecurrentState {
            actor: nn::LSTMState((t(&v[0]), t(&v[1]))),
            critic: nn::LSTMState((t(&v[2]), t(&v[3]))),
        }
    }
}

/// What one forward pass gives for a batch of sequences.
#[derive(Debug)]
pub struct SeqOutput {
    /// `[T, B, A]` action logits.
    pub logits: Tensor,
    /// `[T, B]` values.
    pub values: Tensor,
}

/// Every weight of a model in a fixed order (variable names sorted), for
/// moving weights between threads and processes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlatWeights {
    /// `(name, shape, values)` per variable, names ascending.
    pub tensors: Vec<(String, Vec<i64>, Vec<f32>)>,
}

/// Serialises every use of torch's global generator (model initialisation),
/// so seeded initialisation is reproducible with other threads around.
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The actor-critic: its variables, both bodies and both heads.
#[derive(Debug)]
pub struct ActorCritic {
    vs: nn::VarStore,
    actor: Body,
    critic: Option<Body>,
    pi: nn::Linear,
    vf: nn::Linear,
    config: PolicyConfig,
    input_dim: i64,
    num_actions: i64,
    /// The precision of the forward pass (weights stay f32).
    compute_kind: Kind,
}

impl ActorCritic {
    /// A model initialised from torch's global generator seeded with
    /// `seed`: the same seed gives the same weights, whatever other threads
    /// do (they build models under the same lock).
    pub fn new_seeded(
        config: &PolicyConfig,
        input_dim: usize,
        num_actions: usize,
        device: Device,
        seed: u64,
    ) -> ActorCritic {
        let _guard = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
        tch::manual_seed(seed as i64);
        ActorCritic::build(config, input_dim, num_actions, device)
    }

    /// A model with arbitrary initial weights (for loading weights into).
    pub fn new(
        config: &PolicyConfig,
        input_dim: usize,
        num_actions: usize,
        device: Device,
    ) -> ActorCritic {
        let _guard = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
        ActorCritic::build(config, input_dim, num_actions, device)
    }

    fn build(
        config: &PolicyConfig,
        input_dim: usize,
        num_actions: usize,
        device: Device,
    ) -> ActorCritic {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let (input, actions) = (input_dim as i64, num_actions as i64);
        let actor = Body::new(&(&root / "actor"), input, config);
        let critic = (!config.shared_lstm).then(|| Body::new(&(&root / "critic"), input, config));
        let features = if config.lstm_first {
            config.mlp_hidden
        } else {
            config.hidden
        };
        let pi = orthogonal_linear(&root / "pi", features, actions, 0.01);
        let vf = orthogonal_linear(&root / "vf", features, 1, 1.0);
        ActorCritic {
            vs,
            actor,
            critic,
            pi,
            vf,
            config: config.clone(),
            input_dim: input,
            num_actions: actions,
            compute_kind: Kind::Float,
        }
    }

    /// The variables (for the optimiser and checkpoints).
    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    /// Mutable variables (for loading checkpoints).
    pub fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }

    /// The shape config.
    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    /// The input width.
    pub fn input_dim(&self) -> usize {
        self.input_dim as usize
    }

    /// Computes the forward pass in bfloat16 (`true`) or f32 (the default);
    /// the weights, their gradients and the outputs stay f32.
    pub fn set_bf16(&mut self, bf16: bool) {
        self.compute_kind = if bf16 { Kind::BFloat16 } else { Kind::Float };
    }

    /// Whether the forward pass computes in bfloat16 ([`Self::set_bf16`]).
    pub fn bf16(&self) -> bool {
        self.compute_kind == Kind::BFloat16
    }

    /// The number of actions.
    pub fn num_actions(&self) -> usize {
        self.num_actions as usize
    }

    /// Zero state for `batch` environments.
    pub fn zero_state(&self, batch: usize) -> RecurrentState {
        let z = || self.actor.zero_state(batch as i64);
        RecurrentState {
            actor: z(),
            critic: z(),
        }
    }

    /// Sequences: `obs [T, B, in]`, `starts [T, B]` (1 where an episode
    /// starts; the state is zeroed before that step), from `state`, by the
    /// step loop. Returns the outputs and the state after the last step.
    pub fn forward_seq(
        &self,
        obs: &Tensor,
        starts: &Tensor,
        state: &RecurrentState,
    ) -> (SeqOutput, RecurrentState) {
        let (out, last) = self.forward_with(
            obs,
            &starts_from_tensor(starts),
            state,
            SequenceMethod::StepLoop,
        );
        (out, last.expect("the step loop gives the final state"))
    }

    /// Sequences as [`ActorCritic::forward_seq`], with `starts` given as
    /// `[T, B]` booleans and the recurrent runs done by `method` (all exact);
    /// the final state where the method gives it. What training calls.
    pub fn forward_with(
        &self,
        obs: &Tensor,
        starts: &[bool],
        state: &RecurrentState,
        method: SequenceMethod,
    ) -> (SeqOutput, Option<RecurrentState>) {
        let kind = self.compute_kind;
        let (a, actor_state) = self.actor.seq(obs, starts, &state.actor, method, kind);
        let (c, critic_state) = match &self.critic {
            Some(body) => body.seq(obs, starts, &state.critic, method, kind),
            None => (
                a.detach(),
                actor_state
                    .as_ref()
                    .map(|s| nn::LSTMState((s.0.0.shallow_clone(), s.0.1.shallow_clone()))),
            ),
        };
        let out = SeqOutput {
            logits: linear(&a, &self.pi, kind).to_kind(Kind::Float),
            values: linear(&c, &self.vf, kind)
                .to_kind(Kind::Float)
                .squeeze_dim(-1),
        };
        let state = actor_state
            .zip(critic_state)
            .map(|(actor, critic)| RecurrentState { actor, critic });
        (out, state)
    }

    /// The actor and the critic as two handles on this model's variables,
    /// each `Send`, so their passes can run on two threads at once; `None`
    /// with a shared LSTM (the critic reads the actor's features). Each gives
    /// what [`ActorCritic::forward_with`] gives for it, bit for bit.
    pub fn networks(&self) -> Option<(ActorNetwork, CriticNetwork)> {
        let critic = self.critic.as_ref()?;
        let network = |body: &Body, head: &nn::Linear| Network {
            body: body.handle(),
            head: linear_handle(head),
            kind: self.compute_kind,
        };
        Some((
            ActorNetwork(network(&self.actor, &self.pi)),
            CriticNetwork(network(critic, &self.vf)),
        ))
    }

    /// One step for `B` environments (`obs [B, in]`, `starts [B]`):
    /// logits `[B, A]`, values `[B]`, and the next state. No autograd.
    pub fn step(
        &self,
        obs: &Tensor,
        starts: &Tensor,
        state: &RecurrentState,
    ) -> (Tensor, Tensor, RecurrentState) {
        tch::no_grad(|| {
            let (out, next) = self.forward_seq(&obs.unsqueeze(0), &starts.unsqueeze(0), state);
            (out.logits.squeeze_dim(0), out.values.squeeze_dim(0), next)
        })
    }

    /// The actor alone for one step of `B` environments: logits `[B, A]`
    /// and the next state, whose critic part is `state`'s, untouched — what
    /// acting needs (evaluation, the policy server), the critic's pass left
    /// out. The logits are [`ActorCritic::step`]'s, bit for bit. No autograd.
    pub fn act_step(
        &self,
        obs: &Tensor,
        starts: &Tensor,
        state: &RecurrentState,
    ) -> (Tensor, RecurrentState) {
        tch::no_grad(|| {
            let kind = self.compute_kind;
            let (features, next) = self.actor.seq(
                &obs.unsqueeze(0),
                &starts_from_tensor(&starts.unsqueeze(0)),
                &state.actor,
                SequenceMethod::StepLoop,
                kind,
            );
            let logits = linear(&features, &self.pi, kind)
                .to_kind(Kind::Float)
                .squeeze_dim(0);
            let critic = nn::LSTMState((
                state.critic.0.0.shallow_clone(),
                state.critic.0.1.shallow_clone(),
            ));
            let actor = next.expect("the step loop gives the final state");
            (logits, RecurrentState { actor, critic })
        })
    }

    /// The values only, for bootstrapping (`obs [B, in]` with the state that
    /// precedes it).
    pub fn values(&self, obs: &Tensor, starts: &Tensor, state: &RecurrentState) -> Tensor {
        self.step(obs, starts, state).1
    }

    /// Every weight, names ascending.
    pub fn to_flat(&self) -> FlatWeights {
        let mut vars: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        FlatWeights {
            tensors: vars
                .into_iter()
                .map(|(name, t)| {
                    let shape = t.size();
                    let values = Vec::<f32>::try_from(t.flatten(0, -1).to_kind(Kind::Float))
                        .expect("f32 weights");
                    (name, shape, values)
                })
                .collect(),
        }
    }

    /// The same network with the same weights on the CPU, through its
    /// [`FlatWeights`]: what evaluation and the policy server run (one
    /// environment at a time, where a GPU's launch latency would dominate),
    /// and a copy that drawing from torch's generator cannot change.
    pub fn cpu_copy(&self) -> ActorCritic {
        let mut copy = ActorCritic::new(
            self.config(),
            self.input_dim(),
            self.num_actions(),
            Device::Cpu,
        );
        copy.load_flat(&self.to_flat()).expect("same architecture");
        copy
    }

    /// Overwrites every weight from `flat`; refuses a different architecture.
    pub fn load_flat(&mut self, flat: &FlatWeights) -> Result<(), WeightsError> {
        let vars = self.vs.variables();
        if vars.len() != flat.tensors.len() {
            return Err(WeightsError::Count {
                given: flat.tensors.len(),
                expected: vars.len(),
            });
        }
        for (name, shape, values) in &flat.tensors {
            let Some(var) = vars.get(name) else {
                return Err(WeightsError::Unknown { name: name.clone() });
            };
            if &var.size() != shape || values.len() as i64 != shape.iter().product::<i64>() {
                return Err(WeightsError::Shape {
                    name: name.clone(),
                    given: shape.clone(),
                    expected: var.size(),
                });
            }
        }
        tch::no_grad(|| {
            for (name, shape, values) in &flat.tensors {
                let mut var = vars[name].shallow_clone();
                var.copy_(
                    &Tensor::from_slice(values)
                        .view(shape.as_slice())
                        .to_device(var.device()),
                );
            }
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(config: &PolicyConfig) -> ActorCritic {
        ActorCritic::new_seeded(config, 79, 20, Device::Cpu, 0)
    }

    #[test]
    fn shapes_and_parameter_count() {
        let m = model(&PolicyConfig::default());
        let per_body = (79 * 64 + 64) + (64 * 64 + 64) + 4 * 256 * (64 + 256 + 2);
        let heads = (256 * 20 + 20) + (256 + 1);
        let count: i64 = m
            .var_store()
            .trainable_variables()
            .iter()
            .map(|t| t.numel() as i64)
            .sum();
        assert_eq!(count, 2 * per_body + heads);
        let state = m.zero_state(3);
        let obs = Tensor::zeros([5, 3, 79], (Kind::Float, Device::Cpu));
        let starts = Tensor::zeros([5, 3], (Kind::Float, Device::Cpu));
        let (out, next) = m.forward_seq(&obs, &starts, &state);
        assert_eq!(out.logits.size(), [5, 3, 20]);
        assert_eq!(out.values.size(), [5, 3]);
        assert_eq!(next.actor.0.0.size(), [1, 3, 256]);
    }

    #[test]
    fn each_cell_has_its_weights() {
        for (cell, rnn) in [
            (Cell::Lstm, 4 * 32 * (64 + 32 + 2)),
            (Cell::Gru, 3 * 32 * (64 + 32 + 2)),
            (Cell::MinGru, 2 * 32 * (64 + 1)),
        ] {
            let config = PolicyConfig {
                cell,
                hidden: 32,
                ..PolicyConfig::default()
            };
            let m = model(&config);
            let vars = m.var_store().variables();
            let count: i64 = vars.values().map(|t| t.numel() as i64).sum();
            let per_body = (79 * 64 + 64) + (64 * 64 + 64) + rnn;
            assert_eq!(count, 2 * per_body + (32 * 20 + 20) + 33, "{cell:?}");
            assert_eq!(
                vars.keys().filter(|k| k.starts_with("actor.lstm.")).count(),
                if cell == Cell::Lstm { 4 } else { 0 },
                "{cell:?}: only the LSTM keeps the paper's names"
            );
            // The state keeps its two parts whatever the cell; a GRU's and
            // minGRU's c stays zero.
            let obs = Tensor::randn([4, 2, 79], (Kind::Float, Device::Cpu));
            let starts = Tensor::zeros([4, 2], (Kind::Float, Device::Cpu));
            let (_, next) = m.forward_seq(&obs, &starts, &m.zero_state(2));
            let c_norm = f64::try_from(next.actor.0.1.abs().sum(Kind::Float)).unwrap();
            assert_eq!(c_norm == 0.0, !cell.has_c(), "{cell:?}");
        }
    }

    #[test]
    fn acting_alone_gives_the_steps_logits_bit_for_bit() {
        for config in [
            PolicyConfig::default(),
            PolicyConfig {
                shared_lstm: true,
                ..PolicyConfig::default()
            },
            PolicyConfig {
                cell: Cell::MinGru,
                hidden: 16,
                ..PolicyConfig::default()
            },
        ] {
            let m = model(&config);
            let obs = Tensor::randn([5, 3, 79], (Kind::Float, Device::Cpu));
            let starts =
                Tensor::from_slice(&[1f32, 1., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0.])
                    .view([5, 3]);
            let (mut both, mut alone) = (m.zero_state(3), m.zero_state(3));
            for t in 0..5 {
                let (logits, _, next) = m.step(&obs.get(t), &starts.get(t), &both);
                let (acted, next_alone) = m.act_step(&obs.get(t), &starts.get(t), &alone);
                assert!(logits.equal(&acted), "{config:?} t={t}");
                assert!(next.actor.0.0.equal(&next_alone.actor.0.0));
                assert!(next.actor.0.1.equal(&next_alone.actor.0.1));
                (both, alone) = (next, next_alone);
            }
        }
    }

    #[test]
    fn heads_are_initialised_as_sb3() {
        let m = model(&PolicyConfig::default());
        let vars = m.var_store().variables();
        let pi = &vars["pi.weight"];
        // Orthogonal with gain g: rows of W (20 × 256) are orthonormal times g.
        let gram = pi.matmul(&pi.tr());
        let eye = Tensor::eye(20, (Kind::Float, Device::Cpu)) * 0.01 * 0.01;
        assert!(f64::try_from((gram - eye).abs().max()).unwrap() < 1e-6);
        assert_eq!(
            f64::try_from(vars["pi.bias"].abs().sum(Kind::Float)).unwrap(),
            0.0
        );
        let l1 = &vars["actor.l1.weight"]; // 64 × 79: orthonormal rows times √2
        let gram = l1.matmul(&l1.tr());
        let eye = Tensor::eye(64, (Kind::Float, Device::Cpu)) * 2.0;
        assert!(f64::try_from((gram - eye).abs().max()).unwrap() < 1e-4);
        let k = 1.0 / 16.0;
        let lstm_max = f64::try_from(vars["actor.lstm.weight_hh_l0"].abs().max()).unwrap();
        assert!(
            lstm_max <= k && lstm_max > 0.9 * k,
            "uniform in ±1/√256: {lstm_max}"
        );
    }

    #[test]
    fn sequence_equals_steps_and_starts_zero_the_state() {
        for config in [
            PolicyConfig::default(),
            PolicyConfig {
                lstm_first: true,
                ..PolicyConfig::default()
            },
            PolicyConfig {
                shared_lstm: true,
                ..PolicyConfig::default()
            },
            PolicyConfig {
                cell: Cell::Gru,
                hidden: 32,
                ..PolicyConfig::default()
            },
            PolicyConfig {
                cell: Cell::MinGru,
                hidden: 32,
                lstm_first: true,
                ..PolicyConfig::default()
            },
        ] {
            let m = model(&config);
            let obs = Tensor::randn([6, 2, 79], (Kind::Float, Device::Cpu));
            let starts = Tensor::from_slice(&[1f32, 1., 0., 0., 0., 1., 0., 0., 1., 0., 0., 0.])
                .view([6, 2]);
            let (seq, _) = m.forward_seq(&obs, &starts, &m.zero_state(2));
            let mut state = m.zero_state(2);
            for t in 0..6 {
                let (logits, values, next) = m.step(&obs.get(t), &starts.get(t), &state);
                assert!(
                    logits.allclose(&seq.logits.get(t), 1e-5, 1e-6, false),
                    "{config:?} t={t}"
                );
                assert!(values.allclose(&seq.values.get(t), 1e-5, 1e-6, false));
                state = next;
            }
            // A start at t=4 of env 0 makes its outputs from t=4 on independent of
            // what came before.
            let (other, _) = m.forward_seq(
                &obs.narrow(0, 4, 2),
                &starts.narrow(0, 4, 2),
                &m.zero_state(2),
            );
            let tail = seq.logits.narrow(0, 4, 2).select(1, 0);
            assert!(tail.allclose(&other.logits.select(1, 0), 1e-5, 1e-6, false));
        }
    }

    #[test]
    fn bf16_forward_is_close_to_f32_and_trains_f32_weights() {
        let mut m = model(&PolicyConfig::default());
        let obs = Tensor::randn([8, 4, 79], (Kind::Float, Device::Cpu));
        let starts: Vec<bool> = (0..32).map(|i| i < 4 || i % 7 == 0).collect();
        let state = m.zero_state(4);
        let (f32_out, _) = m.forward_with(&obs, &starts, &state, SequenceMethod::Bucketed);
        m.set_bf16(true);
        for method in [
            SequenceMethod::StepLoop,
            SequenceMethod::Packed,
            SequenceMethod::Bucketed,
            SequenceMethod::Chunked,
        ] {
            let (out, _) = m.forward_with(&obs, &starts, &state, method);
            assert_eq!(out.logits.kind(), Kind::Float);
            let err = f64::try_from((&out.values - &f32_out.values).abs().max()).unwrap();
            assert!(err < 0.05, "{method:?}: bf16 values differ by {err}");
            out.values.sum(Kind::Float).backward();
        }
        let g = m.var_store().variables()["critic.lstm.weight_hh_l0"].grad();
        assert!(g.defined() && g.kind() == Kind::Float);
    }

    #[test]
    fn the_two_networks_give_the_models_outputs_and_gradients_from_another_thread() {
        let m = model(&PolicyConfig::default());
        let obs = Tensor::randn([8, 4, 79], (Kind::Float, Device::Cpu));
        let starts: Vec<bool> = (0..32).map(|i| i < 4 || i % 5 == 0).collect();
        let state = m.zero_state(4);
        let (whole, _) = m.forward_with(&obs, &starts, &state, SequenceMethod::Bucketed);
        let (actor, critic) = m.networks().expect("separate networks");
        let (critic_obs, critic_state) = (
            obs.shallow_clone(),
            nn::LSTMState((
                state.critic.0.0.shallow_clone(),
                state.critic.0.1.shallow_clone(),
            )),
        );
        let critic_starts = starts.as_slice();
        let values = std::thread::scope(|s| {
            let other = s.spawn(move || {
                let (v, _) = critic.values(
                    &critic_obs,
                    critic_starts,
                    &critic_state,
                    SequenceMethod::Bucketed,
                );
                v.sum(Kind::Float).backward();
                v.detach()
            });
            other.join().unwrap()
        });
        let (logits, _) = actor.logits(&obs, &starts, &state.actor, SequenceMethod::Bucketed);
        assert!(logits.equal(&whole.logits) && values.equal(&whole.values));
        let vars = m.var_store().variables();
        assert!(vars["critic.lstm.weight_hh_l0"].grad().defined());
        assert!(!vars["actor.lstm.weight_hh_l0"].grad().defined());
        let shared = model(&PolicyConfig {
            shared_lstm: true,
            ..PolicyConfig::default()
        });
        assert!(shared.networks().is_none());
    }

    #[test]
    fn flat_weights_round_trip() {
        let a = model(&PolicyConfig::default());
        let mut b = ActorCritic::new_seeded(&PolicyConfig::default(), 79, 20, Device::Cpu, 1);
        assert_ne!(a.to_flat(), b.to_flat());
        b.load_flat(&a.to_flat()).unwrap();
        assert_eq!(a.to_flat(), b.to_flat());
        let mut c = ActorCritic::new(
            &PolicyConfig {
                hidden: 8,
                ..PolicyConfig::default()
            },
            79,
            20,
            Device::Cpu,
        );
        let e = c.load_flat(&a.to_flat()).unwrap_err();
        assert!(matches!(e, WeightsError::Shape { .. }), "{e}");
        assert!(e.to_string().contains("shape"), "{e}");
    }
}
