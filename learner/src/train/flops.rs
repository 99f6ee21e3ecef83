//! The arithmetic of one RecurrentPPO update, counted: the matrix products
//! of both networks' forward and backward passes over every epoch — what
//! the update benchmark sets against the machine's compute bound. Element-
//! wise work (the gates' nonlinearities, tanh, softmax, Adam) is left out:
//! at the paper's widths it is under 2 % of the products.

use dialnav_common::agent::policy::PolicyConfig;

use crate::train::ppo::{AdvantageEstimator, PpoConfig, PpoRatio};

/// Floating-point operations of one network's forward matrix products for
/// one row (one environment step): `2·m·k` per `[m, k]` weight, the cell's
/// (the LSTM's `4H × input` and `4H × H`, the GRU's `3H × …`, minGRU's
/// `2H × input` alone), the two MLP layers and the head of `outputs`; and,
/// apart, the first layer's share (its backward needs no input gradient).
fn network_forward_per_row(policy: &PolicyConfig, input_dim: f64, outputs: f64) -> (f64, f64) {
    let (m, h) = (policy.mlp_hidden as f64, policy.hidden as f64);
    let gates = policy.cell.gates() as f64;
    let reads_state = if policy.cell.reads_state() { h } else { 0.0 };
    let lstm = |input: f64| 2.0 * gates * h * (input + reads_state);
    if policy.lstm_first {
        let first = lstm(input_dim);
        (first + 2.0 * h * m + 2.0 * m * m + 2.0 * m * outputs, first)
    } else {
        let first = 2.0 * input_dim * m;
        (first + 2.0 * m * m + lstm(m) + 2.0 * h * outputs, first)
    }
}

/// Floating-point operations of the matrix products of one update of
/// `ppo` on a `[n_steps, num_envs]` rollout: per epoch and row, each
/// network's forward (F) and backward (2F less the first layer's input
/// gradient), plus one no-grad forward of both over the rollout where the
/// update needs the current policy (V-trace or the decoupled ratio). A
/// shared LSTM counts one body and the value head on its detached features.
pub fn update_flops(
    policy: &PolicyConfig,
    ppo: &PpoConfig,
    input_dim: usize,
    num_actions: usize,
) -> f64 {
    let input = input_dim as f64;
    let (actor, actor_first) = network_forward_per_row(policy, input, num_actions as f64);
    let (critic, critic_first) = if policy.shared_lstm {
        // The value head alone, on the actor's detached features.
        let features = if policy.lstm_first {
            policy.mlp_hidden
        } else {
            policy.hidden
        };
        (2.0 * features as f64, 2.0 * features as f64)
    } else {
        network_forward_per_row(policy, input, 1.0)
    };
    let forward = actor + critic;
    let backward = 2.0 * forward - actor_first - critic_first;
    let rows = (ppo.num_envs * ppo.n_steps) as f64;
    let current_policy =
        ppo.estimator() == AdvantageEstimator::Vtrace || ppo.ppo_ratio() == PpoRatio::Decoupled;
    let no_grad = if current_policy { forward * rows } else { 0.0 };
    (forward + backward) * rows * ppo.n_epochs as f64 + no_grad
}

#[cfg(test)]
mod tests {
    use super::*;
    use dialnav_common::agent::sequence::Cell;

    /// The paper's networks (79 inputs, 20 actions: the joint policy), by
    /// hand: actor 2·79·64 + 2·64·64 + 2·1024·(64 + 256) + 2·256·20 =
    /// 683,904 per row, critic 674,176 (head 2·256); backward 2 × 1,358,080
    /// − 2 · 10,112; 4,096 rows × 10 epochs.
    #[test]
    fn the_papers_update_by_hand() {
        let ppo = PpoConfig::default();
        let flops = update_flops(&PolicyConfig::default(), &ppo, 79, 20);
        let per_row = 1_358_080.0 + (2.0 * 1_358_080.0 - 2.0 * 10_112.0);
        assert_eq!(flops, per_row * 4096.0 * 10.0);
        assert_eq!(flops, 166_052_495_360.0);
        // V-trace adds one no-grad forward of the rollout.
        let vtrace = PpoConfig {
            advantages: Some(AdvantageEstimator::Vtrace),
            ..ppo
        };
        let with = update_flops(&PolicyConfig::default(), &vtrace, 79, 20);
        assert_eq!(with - flops, 1_358_080.0 * 4096.0);
    }

    /// sb3-contrib's order: the LSTM reads the input, the MLP its output.
    #[test]
    fn lstm_first_moves_the_input_to_the_lstm() {
        let policy = PolicyConfig {
            lstm_first: true,
            mlp_hidden: 2,
            hidden: 3,
            ..PolicyConfig::default()
        };
        let ppo = PpoConfig {
            num_envs: 1,
            n_steps: 1,
            n_epochs: 1,
            ..PpoConfig::default()
        };
        // Per network: LSTM 2·12·(5 + 3) = 192 (the first layer), 2·3·2 = 12,
        // 2·2·2 = 8, head 2·2·out.
        let (actor, critic) = (
            192.0 + 12.0 + 8.0 + 2.0 * 2.0 * 4.0,
            192.0 + 12.0 + 8.0 + 4.0,
        );
        let expected = 3.0 * (actor + critic) - 2.0 * 192.0;
        assert_eq!(update_flops(&policy, &ppo, 5, 4), expected);
    }

    /// The GRU has three gates where the LSTM has four; minGRU two, on the
    /// input only.
    #[test]
    fn each_cell_counts_its_gates() {
        let ppo = PpoConfig {
            num_envs: 1,
            n_steps: 1,
            n_epochs: 1,
            ..PpoConfig::default()
        };
        let count = |cell| {
            let policy = PolicyConfig {
                cell,
                mlp_hidden: 2,
                hidden: 3,
                ..PolicyConfig::default()
            };
            update_flops(&policy, &ppo, 5, 4)
        };
        // Per network and row the cell's products are 2·g·3·(2 + 3) for the
        // fused cells, 2·2·3·2 for minGRU; three passes' worth (F + 2F) each
        // for actor and critic.
        let lstm = count(Cell::Lstm);
        assert_eq!(lstm - count(Cell::Gru), 2.0 * 3.0 * 2.0 * 3.0 * 5.0);
        assert_eq!(lstm - count(Cell::MinGru), 2.0 * 3.0 * (120.0 - 24.0));
    }
}
