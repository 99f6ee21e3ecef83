//! Configs, methods and modes between wire and domain types.

use dialnav_common::agent::policy::PolicyConfig;
use dialnav_common::agent::rollout::StalenessPolicy;
use dialnav_common::agent::sequence::Cell;
use dialnav_common::env::config::EnvConfig;
use dialnav_common::env::input::InputKind;

use crate::{Rejection, WireCode, WireError, pb};

/// The method a run trains, on the wire.
pub fn method_to_wire(kind: InputKind) -> pb::Method {
    match kind {
        InputKind::Joint => pb::Method::Joint,
        InputKind::DpP => pb::Method::DpP,
    }
}

/// The method from its wire value; `field` names where it came from.
pub fn method_from_wire(value: i32, field: &str) -> Result<InputKind, WireError> {
    match pb::Method::try_from(value) {
        Ok(pb::Method::Joint) => Ok(InputKind::Joint),
        Ok(pb::Method::DpP) => Ok(InputKind::DpP),
        _ => Err(WireError::new(
            WireCode::InvalidArgument,
            Rejection::OutOfRange,
            field,
            format!("unknown method {value}"),
        )),
    }
}

/// The staleness policy on the wire: mode and lag.
pub fn staleness_to_wire(policy: StalenessPolicy) -> (pb::Mode, u32) {
    match policy {
        StalenessPolicy::Sync => (pb::Mode::Sync, 0),
        StalenessPolicy::Async { max_policy_lag } => (pb::Mode::Async, max_policy_lag),
    }
}

/// The staleness policy from its wire mode and lag.
pub fn staleness_from_wire(mode: i32, max_policy_lag: u32) -> Result<StalenessPolicy, WireError> {
    match pb::Mode::try_from(mode) {
        Ok(pb::Mode::Sync) => Ok(StalenessPolicy::Sync),
        Ok(pb::Mode::Async) => Ok(StalenessPolicy::Async { max_policy_lag }),
        _ => Err(WireError::new(
            WireCode::InvalidArgument,
            Rejection::OutOfRange,
            "JoinResponse.mode",
            format!("unknown mode {mode}"),
        )),
    }
}

/// The simulator config on the wire.
pub fn env_config_to_wire(c: &EnvConfig) -> pb::EnvConfig {
    pb::EnvConfig {
        num_requirements: c.num_requirements as u32,
        p_user_start_with_robot: c.p_user_start_with_robot,
        p_hear_same_room: c.p_hear_same_room,
        p_hear_other_room: c.p_hear_other_room,
        p_feedback_flip: c.p_feedback_flip,
        p_nav_success: c.p_nav_success,
        p_user_follow_noise: c.p_user_follow_noise,
        p_user_follow_unguided: c.p_user_follow_unguided,
        p_user_wander: c.p_user_wander,
        max_steps: c.max_steps,
        rd_max_repeats: c.rd_max_repeats,
        houses: c.houses.clone(),
    }
}

/// The simulator config from the wire (validated where a simulator is built).
pub fn env_config_from_wire(c: &pb::EnvConfig) -> EnvConfig {
    EnvConfig {
        num_requirements: c.num_requirements as usize,
        p_user_start_with_robot: c.p_user_start_with_robot,
        p_hear_same_room: c.p_hear_same_room,
        p_hear_other_room: c.p_hear_other_room,
        p_feedback_flip: c.p_feedback_flip,
        p_nav_success: c.p_nav_success,
        p_user_follow_noise: c.p_user_follow_noise,
        p_user_follow_unguided: c.p_user_follow_unguided,
        p_user_wander: c.p_user_wander,
        max_steps: c.max_steps,
        rd_max_repeats: c.rd_max_repeats,
        houses: c.houses.clone(),
    }
}

/// The network's shape on the wire.
pub fn policy_config_to_wire(c: &PolicyConfig) -> pb::PolicyConfig {
    pb::PolicyConfig {
        mlp_hidden: c.mlp_hidden,
        hidden: c.hidden,
        lstm_first: c.lstm_first,
        shared_lstm: c.shared_lstm,
        cell: match c.cell {
            Cell::Lstm => pb::RecurrentCell::Lstm,
            Cell::Gru => pb::RecurrentCell::Gru,
            Cell::MinGru => pb::RecurrentCell::MinGru,
        } as i32,
    }
}

/// The network's shape from the wire, validated.
pub fn policy_config_from_wire(c: &pb::PolicyConfig) -> Result<PolicyConfig, WireError> {
    let cell = match pb::RecurrentCell::try_from(c.cell) {
        Ok(pb::RecurrentCell::Lstm) => Cell::Lstm,
        Ok(pb::RecurrentCell::Gru) => Cell::Gru,
        Ok(pb::RecurrentCell::MinGru) => Cell::MinGru,
        Err(_) => {
            return Err(WireError::new(
                WireCode::InvalidArgument,
                Rejection::OutOfRange,
                "PolicyConfig.cell",
                format!("{}: not a recurrent cell of this build", c.cell),
            ));
        }
    };
    let config = PolicyConfig {
        mlp_hidden: c.mlp_hidden,
        cell,
        hidden: c.hidden,
        lstm_first: c.lstm_first,
        shared_lstm: c.shared_lstm,
    };
    config.validate().map_err(|e| {
        WireError::new(
            WireCode::InvalidArgument,
            Rejection::OutOfRange,
            format!("PolicyConfig.{}", e.field),
            e.message,
        )
    })?;
    Ok(config)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_round_trip() {
        let env = EnvConfig {
            num_requirements: 2,
            p_feedback_flip: 0.25,
            max_steps: 33,
            houses: vec!["a".into(), "b".into()],
            ..EnvConfig::default()
        };
        assert_eq!(env_config_from_wire(&env_config_to_wire(&env)), env);
        for cell in Cell::ALL {
            let policy = PolicyConfig {
                mlp_hidden: 32,
                cell,
                hidden: 16,
                lstm_first: true,
                shared_lstm: true,
            };
            assert_eq!(
                policy_config_from_wire(&policy_config_to_wire(&policy)).unwrap(),
                policy
            );
        }
        let mut unknown = policy_config_to_wire(&PolicyConfig::default());
        unknown.cell = 9;
        let e = policy_config_from_wire(&unknown).unwrap_err();
        assert!(e.to_string().contains("PolicyConfig.cell"), "{e}");
        for kind in [InputKind::Joint, InputKind::DpP] {
            assert_eq!(
                method_from_wire(method_to_wire(kind) as i32, "m").unwrap(),
                kind
            );
        }
        for s in [
            StalenessPolicy::Sync,
            StalenessPolicy::Async { max_policy_lag: 3 },
        ] {
            let (mode, lag) = staleness_to_wire(s);
            assert_eq!(staleness_from_wire(mode as i32, lag).unwrap(), s);
        }
    }

    #[test]
    fn unknown_enums_and_bad_shapes_name_the_field() {
        let e = method_from_wire(0, "JoinResponse.method").unwrap_err();
        assert_eq!(e.field, "JoinResponse.method");
        let bad = pb::PolicyConfig {
            mlp_hidden: 0,
            hidden: 8,
            ..Default::default()
        };
        assert_eq!(
            policy_config_from_wire(&bad).unwrap_err().field,
            "PolicyConfig.mlp_hidden"
        );
    }
}
