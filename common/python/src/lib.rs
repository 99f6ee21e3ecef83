//! `dialnav._native`: dialnav's simulator for Python, the native half of
//! the `dialnav` package (its Gymnasium classes are Python, in
//! `python/dialnav/`).
//!
//! Two classes, each a thin shell over dialnav-common:
//! - `SingleEnv` over [`SingleEnv`](dialnav_common::env::single::SingleEnv):
//!   one environment, reset and stepped by the caller, with its turns as
//!   the paper's acts and as transcript text;
//! - `VecEnv` over [`EnvBatch`]: N environments stepped in one call into
//!   NumPy arrays the object owns and hands out once, so a step allocates
//!   nothing.
//!
//! Every refusal (a bad domain file, config key, method or action) is a
//! Python `ValueError` whose message names what was wrong; a step after the
//! episode ended is a `RuntimeError`.

use std::path::PathBuf;
use std::sync::Arc;

use dialnav_common::env::act::{Action, feedback_act};
use dialnav_common::env::batch::{BatchError, EnvBatch};
use dialnav_common::env::config::EnvConfig;
use dialnav_common::env::domain::Domain;
use dialnav_common::env::ids::{EntityId, HouseId};
use dialnav_common::env::input::{InputKind, RunShape};
use dialnav_common::env::seeds::eval_episode_seed;
use dialnav_common::env::sim::Sim;
use dialnav_common::env::single::{SingleEnv as Single, SingleEnvError};
use dialnav_common::env::transcript::{outcome_line, step_lines, task_lines};
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

/// The method's input kind, by the name `learner --method` takes.
fn input_kind(method: &str) -> PyResult<InputKind> {
    match method {
        "joint" => Ok(InputKind::Joint),
        "dp-p" => Ok(InputKind::DpP),
        other => Err(PyValueError::new_err(format!(
            "method {other:?} is not one of \"joint\", \"dp-p\""
        ))),
    }
}

/// The simulator of a domain file (the paper's when `None`) and a config:
/// a dict of `EnvConfig`'s fields, a path to such a TOML file, or `None`
/// for ENV_SPEC's defaults.
fn build_sim(domain: Option<PathBuf>, env_config: Option<&Bound<'_, PyAny>>) -> PyResult<Arc<Sim>> {
    let invalid = |e: &dyn std::fmt::Display| PyValueError::new_err(e.to_string());
    let domain = match domain {
        None => Domain::paper(),
        Some(path) => Domain::load(&path).map_err(|e| invalid(&e))?,
    };
    let (config, source) = match env_config {
        None => (EnvConfig::default(), "<defaults>".to_owned()),
        Some(c) if c.is_instance_of::<PyDict>() => {
            // As TOML text, so a dict is read by exactly the code that reads
            // a file, with its messages naming the key.
            let table: toml::Table = pythonize::depythonize(c).map_err(|e| {
                PyValueError::new_err(format!(
                    "env_config: {e} (values are numbers, strings, booleans and lists)"
                ))
            })?;
            let text = toml::to_string(&table)
                .map_err(|e| PyValueError::new_err(format!("env_config: {e}")))?;
            let config = EnvConfig::from_toml_str(&text, "env_config").map_err(|e| invalid(&e))?;
            (config, "env_config".to_owned())
        }
        Some(c) => {
            let path: PathBuf = c.extract().map_err(|_| {
                PyValueError::new_err(
                    "env_config must be a dict of the [env] fields, a path to a TOML file, or None",
                )
            })?;
            let config = EnvConfig::load(&path).map_err(|e| invalid(&e))?;
            (config, path.display().to_string())
        }
    };
    Sim::new(Arc::new(domain), config, &source)
        .map(Arc::new)
        .map_err(|e| invalid(&e))
}

/// What both classes report about their simulator, as a dict: rooms,
/// entities (room, slot, values), houses, the entrance, max_steps, the
/// input width and the action count and names.
fn describe<'py>(py: Python<'py>, sim: &Sim, kind: InputKind) -> PyResult<Bound<'py, PyDict>> {
    let d = sim.domain();
    let shape = RunShape::new(kind, sim);
    let out = PyDict::new(py);
    out.set_item("source", &d.source)?;
    out.set_item("rooms", &d.rooms)?;
    out.set_item("entrance", d.entrance.index())?;
    let entities = PyList::empty(py);
    for e in &d.entities {
        let item = PyDict::new(py);
        item.set_item("room", d.room_name(e.room))?;
        item.set_item("slot", &e.slot)?;
        item.set_item("values", &e.values)?;
        entities.append(item)?;
    }
    out.set_item("entities", entities)?;
    let houses: Vec<&str> = d.houses.iter().map(|h| h.name.as_str()).collect();
    out.set_item("houses", houses)?;
    out.set_item("max_steps", sim.config().max_steps)?;
    out.set_item("input_dim", shape.input_dim)?;
    out.set_item("num_actions", shape.num_actions)?;
    out.set_item("actions", action_names(sim, kind))?;
    Ok(out)
}

/// The policy's actions in index order, as acts without a house's values:
/// ENV_SPEC §3's environment actions for the joint method, the E informs
/// and report for DP+P.
fn action_names(sim: &Sim, kind: InputKind) -> Vec<String> {
    let d = sim.domain();
    let space = sim.actions();
    let name = |a: Action| {
        let act = a.act(d, HouseId(0));
        match a {
            Action::Inform(_) => format!(
                "inform-{}-{}",
                act.domain.unwrap_or("none"),
                act.slot.unwrap_or("none")
            ),
            _ => format!("{}-{}", act.intent, act.domain.unwrap_or("none")),
        }
    };
    match kind {
        InputKind::Joint => (0..space.len())
            .filter_map(|i| space.decode(i))
            .map(name)
            .collect(),
        InputKind::DpP => (0..d.num_entities())
            .map(|e| name(Action::Inform(EntityId::from_index(e))))
            .chain(std::iter::once("report".to_owned()))
            .collect(),
    }
}

/// One environment, reset and stepped by its caller.
#[pyclass(module = "dialnav._native")]
struct SingleEnv {
    env: Single,
}

#[pymethods]
impl SingleEnv {
    /// `SingleEnv(domain=None, env_config=None, method="joint", seed=0)`.
    #[new]
    #[pyo3(signature = (domain=None, env_config=None, method="joint", seed=0))]
    fn new(
        domain: Option<PathBuf>,
        env_config: Option<&Bound<'_, PyAny>>,
        method: &str,
        seed: u64,
    ) -> PyResult<SingleEnv> {
        let kind = input_kind(method)?;
        let sim = build_sim(domain, env_config)?;
        Ok(SingleEnv {
            env: Single::new(sim, kind, seed),
        })
    }

    /// Starts the first episode of `seed`'s stream, or with `seed=None` the
    /// next episode of the current stream, or with `episode_seed` that
    /// episode itself.
    #[pyo3(signature = (seed=None, episode_seed=None))]
    fn reset(&mut self, seed: Option<u64>, episode_seed: Option<u64>) {
        match (seed, episode_seed) {
            (_, Some(e)) => {
                if let Some(s) = seed {
                    self.env.reseed(s);
                }
                self.env.start(e)
            }
            (Some(s), None) => self.env.reseed(s),
            (None, None) => self.env.next_episode(),
        }
    }

    /// One step with action index `action`: `(reward, terminated,
    /// truncated, success)`, `success` `None` until the episode ends.
    fn step(&mut self, action: i64) -> PyResult<(f32, bool, bool, Option<bool>)> {
        let index = u64::try_from(action)
            .map_err(|_| PyValueError::new_err(format!("action {action} is negative")))?;
        let s = self.env.step(index).map_err(|e| match e {
            SingleEnvError::OutOfRange { .. } => PyValueError::new_err(e.to_string()),
            SingleEnvError::Finished { .. } => PyRuntimeError::new_err(e.to_string()),
        })?;
        Ok((
            s.reward,
            s.terminated,
            s.truncated,
            s.stats.map(|x| x.success),
        ))
    }

    /// Writes the policy input into `out` (float32, `[input_dim]`).
    fn write_input(&self, out: &Bound<'_, PyArray1<f32>>) -> PyResult<()> {
        let mut rw = out.readwrite();
        let dst = rw.as_slice_mut()?;
        let src = self.env.input();
        if dst.len() != src.len() {
            return Err(PyValueError::new_err(format!(
                "out has {} floats, the input {}",
                dst.len(),
                src.len()
            )));
        }
        dst.copy_from_slice(src);
        Ok(())
    }

    /// What the robot observes (ENV_SPEC §5): `(robot_room, user_present,
    /// feedback, t)`, feedback 0 none, 1 positive, 2 negative.
    fn raw_observation(&self) -> (usize, bool, usize, u32) {
        let o = self.env.observation();
        (
            o.robot_room.index(),
            o.user_present,
            o.feedback.index(),
            o.t,
        )
    }

    /// The last step's environment steps (one, or a DP+P decision's
    /// several), each a dict: `t`, `robot_act`, `user_dialog_act`,
    /// `user_nav_act` (the paper's `intent-domain-slot-value` acts),
    /// `robot_room`, `user_room` (names), `reward`.
    fn turns<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let d = self.env.sim().domain();
        let house = self.env.state().house();
        let out = PyList::empty(py);
        for s in self.env.turns() {
            let turn = PyDict::new(py);
            turn.set_item("t", s.t)?;
            turn.set_item("robot_act", s.action.act(d, house).to_string())?;
            turn.set_item(
                "user_dialog_act",
                feedback_act(d, house, s.action, s.feedback).to_string(),
            )?;
            turn.set_item("user_nav_act", s.user_move.act(d).to_string())?;
            turn.set_item("robot_room", d.room_name(s.robot_room))?;
            turn.set_item("user_room", d.room_name(s.user_room))?;
            turn.set_item("reward", s.reward)?;
            turn.set_item("feedback", s.feedback.name())?;
            out.append(turn)?;
        }
        Ok(out)
    }

    /// The episode's task and start (right after a reset), else the last
    /// step's turns, with the outcome once the episode is over: the lines
    /// `learner transcript` prints.
    fn render(&self) -> String {
        let sim = self.env.sim();
        let state = self.env.state();
        let mut lines: Vec<String> = Vec::new();
        if self.env.turns().is_empty() {
            lines.push(format!("episode seed {:#018x}", self.env.episode_seed()));
            lines.extend(task_lines(sim, state));
        }
        for s in self.env.turns() {
            lines.push(step_lines(sim, state.house(), s));
        }
        if self.env.is_over() {
            lines.push(outcome_line(state, self.env.episode_return()));
        }
        lines.join("\n")
    }

    /// The current episode's house, robot room and user room (names).
    fn rooms(&self) -> (String, String, String) {
        let d = self.env.sim().domain();
        let s = self.env.state();
        (
            d.house(s.house()).name.clone(),
            d.room_name(s.robot_room()).to_owned(),
            d.room_name(s.user_room()).to_owned(),
        )
    }

    /// The current episode's seed.
    #[getter]
    fn episode_seed(&self) -> u64 {
        self.env.episode_seed()
    }

    /// The simulator and the method's spaces, as a dict.
    fn describe<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        describe(py, self.env.sim(), self.env.layout().kind)
    }
}

/// N environments stepped in one call.
#[pyclass(module = "dialnav._native")]
struct VecEnv {
    sim: Arc<Sim>,
    batch: EnvBatch,
    kind: InputKind,
    actions: Vec<u32>,
    /// `[N, input_dim]` float32: the current inputs.
    obs: Py<PyArray2<f32>>,
    /// `[N, input_dim]` float32: the inputs that ended episodes (rows where
    /// `done`).
    final_obs: Py<PyArray2<f32>>,
    /// `[N]` float32.
    rewards: Py<PyArray1<f32>>,
    /// `[N]` bool.
    terminated: Py<PyArray1<bool>>,
    /// `[N]` bool.
    truncated: Py<PyArray1<bool>>,
    /// `[N]` bool: the episode that ended here succeeded (rows where done).
    success: Py<PyArray1<bool>>,
    /// `[N]` int64: the length of the episode that ended here.
    length: Py<PyArray1<i64>>,
    /// `[N]` float64: the proximity rate of the episode that ended here.
    proximity: Py<PyArray1<f64>>,
}

#[pymethods]
impl VecEnv {
    /// `VecEnv(num_envs, domain=None, env_config=None, method="joint",
    /// seed=0)`: environment i plays slot i's training episodes of `seed`,
    /// as `learner local --seed` does.
    #[new]
    #[pyo3(signature = (num_envs, domain=None, env_config=None, method="joint", seed=0))]
    fn new(
        py: Python<'_>,
        num_envs: usize,
        domain: Option<PathBuf>,
        env_config: Option<&Bound<'_, PyAny>>,
        method: &str,
        seed: u64,
    ) -> PyResult<VecEnv> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        let kind = input_kind(method)?;
        let sim = build_sim(domain, env_config)?;
        let batch = EnvBatch::new(sim.clone(), kind, num_envs, seed);
        let dim = batch.layout().dim;
        let env = VecEnv {
            obs: PyArray2::zeros(py, [num_envs, dim], false).unbind(),
            final_obs: PyArray2::zeros(py, [num_envs, dim], false).unbind(),
            rewards: PyArray1::zeros(py, num_envs, false).unbind(),
            terminated: PyArray1::zeros(py, num_envs, false).unbind(),
            truncated: PyArray1::zeros(py, num_envs, false).unbind(),
            success: PyArray1::zeros(py, num_envs, false).unbind(),
            length: PyArray1::zeros(py, num_envs, false).unbind(),
            proximity: PyArray1::zeros(py, num_envs, false).unbind(),
            actions: vec![0; num_envs],
            sim,
            batch,
            kind,
        };
        env.write_obs(py)?;
        Ok(env)
    }

    /// Starts every environment afresh: the first episodes of `seed`'s
    /// streams, or with `seed=None` each stream's next episode.
    #[pyo3(signature = (seed=None))]
    fn reset(&mut self, py: Python<'_>, seed: Option<u64>) -> PyResult<()> {
        match seed {
            Some(s) => {
                let n = self.batch.num_envs();
                self.batch = EnvBatch::new(self.sim.clone(), self.kind, n, s);
            }
            None => self.batch.start_next_episodes(),
        }
        self.write_obs(py)
    }

    /// Steps every environment with its action (int64 `[N]`); writes the
    /// arrays `buffers()` returned and gives how many episodes ended. An
    /// ended episode's environment starts its next episode at once (its
    /// input is then the new episode's; the one that ended it is in
    /// `final_obs`). Refuses the whole step, changing nothing, if an action
    /// is out of range.
    fn step(&mut self, py: Python<'_>, actions: PyReadonlyArray1<'_, i64>) -> PyResult<usize> {
        let a = actions.as_slice()?;
        let n = self.batch.num_envs();
        if a.len() != n {
            return Err(PyValueError::new_err(format!(
                "expected {n} actions, one per environment, got {}",
                a.len()
            )));
        }
        for (i, (&x, slot)) in a.iter().zip(self.actions.iter_mut()).enumerate() {
            *slot = u32::try_from(x).map_err(|_| {
                PyValueError::new_err(format!("action {x} of environment {i} is out of range"))
            })?;
        }
        let batch = &mut self.batch;
        let actions = &self.actions;
        let kind = self.kind;
        py.detach(|| match kind {
            InputKind::Joint => batch.step(actions),
            InputKind::DpP => batch.step_dialog(actions),
        })
        .map_err(|e: BatchError| PyValueError::new_err(e.to_string()))?;
        self.write_obs(py)?;
        copy(py, &self.rewards, self.batch.rewards())?;
        copy(py, &self.terminated, self.batch.terminated())?;
        copy(py, &self.truncated, self.batch.truncated())?;
        let finished = self.batch.finished();
        if !finished.is_empty() {
            let dim = self.batch.layout().dim;
            let src = self.batch.final_obs();
            let mut fo = self.final_obs.bind(py).readwrite();
            let fo = fo.as_slice_mut()?;
            let mut success = self.success.bind(py).readwrite();
            let mut length = self.length.bind(py).readwrite();
            let mut proximity = self.proximity.bind(py).readwrite();
            let (success, length, proximity) = (
                success.as_slice_mut()?,
                length.as_slice_mut()?,
                proximity.as_slice_mut()?,
            );
            for &(i, stats) in finished {
                fo[i * dim..(i + 1) * dim].copy_from_slice(&src[i * dim..(i + 1) * dim]);
                success[i] = stats.success;
                length[i] = i64::from(stats.length);
                proximity[i] = stats.proximity_rate;
            }
        }
        Ok(finished.len())
    }

    /// The arrays `step` and `reset` write, once: `(obs, rewards,
    /// terminated, truncated, final_obs, success, length, proximity)`.
    #[allow(clippy::type_complexity)]
    fn buffers<'py>(
        &self,
        py: Python<'py>,
    ) -> (
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray1<f32>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<i64>>,
        Bound<'py, PyArray1<f64>>,
    ) {
        (
            self.obs.bind(py).clone(),
            self.rewards.bind(py).clone(),
            self.terminated.bind(py).clone(),
            self.truncated.bind(py).clone(),
            self.final_obs.bind(py).clone(),
            self.success.bind(py).clone(),
            self.length.bind(py).clone(),
            self.proximity.bind(py).clone(),
        )
    }

    /// Environment steps the last step took over all environments (N, or
    /// more for DP+P's decisions).
    fn last_env_steps(&self) -> u64 {
        self.batch.last_env_steps()
    }

    /// The simulator and the method's spaces, as a dict.
    fn describe<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        describe(py, self.batch.sim(), self.kind)
    }
}

impl VecEnv {
    fn write_obs(&self, py: Python<'_>) -> PyResult<()> {
        copy(py, &self.obs, self.batch.obs())
    }
}

/// Copies `src` into the whole of `dst`.
fn copy<T: numpy::Element + Copy, D: numpy::ndarray::Dimension>(
    py: Python<'_>,
    dst: &Py<numpy::PyArray<T, D>>,
    src: &[T],
) -> PyResult<()> {
    let mut rw = dst.bind(py).readwrite();
    rw.as_slice_mut()?.copy_from_slice(src);
    Ok(())
}

/// The seed of evaluation episode `episode` of evaluation set `set`
/// (ENV_SPEC §8; `learner eval` plays set 1, training evaluates on set 0).
#[pyfunction]
fn evaluation_episode_seed(set: u64, episode: u64) -> u64 {
    eval_episode_seed(set, episode)
}

/// The native module.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<SingleEnv>()?;
    m.add_class::<VecEnv>()?;
    m.add_function(wrap_pyfunction!(evaluation_episode_seed, m)?)?;
    Ok(())
}
