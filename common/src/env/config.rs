//! `EnvConfig`: every probability and limit of the simulator (ENV_SPEC §2–7),
//! with the spec's defaults.
//!
//! Parsed from TOML with unknown keys rejected, then validated field by
//! field; a domain-dependent check (`validate_for`) runs when a simulator is
//! built for a domain.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::env::domain::Domain;

/// The simulator's parameters. Field names and defaults are ENV_SPEC's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// |Q|: how many distinct entities the user requires (§2).
    pub num_requirements: usize,
    /// Probability that the user starts in the entrance with the robot (§2).
    pub p_user_start_with_robot: f64,
    /// Probability that a co-located user hears an inform about the current room (§4).
    pub p_hear_same_room: f64,
    /// Probability that a co-located user hears an inform about another room (§4).
    pub p_hear_other_room: f64,
    /// Probability that the user's feedback is the opposite of the truth (§4).
    pub p_feedback_flip: f64,
    /// Probability that a goto moves the robot one hop (§4).
    pub p_nav_success: f64,
    /// Probability that a guided user walks somewhere other than the robot's next room (§4).
    pub p_user_follow_noise: f64,
    /// Probability that an unguided co-located user follows a goto anyway (§4).
    pub p_user_follow_unguided: f64,
    /// Probability, after a non-goto step together, that the user wanders to an adjacent room (§4).
    pub p_user_wander: f64,
    /// Steps after which an episode without a report is truncated (§4).
    pub max_steps: u32,
    /// RD+P (success rate): most informs of one entity in a row (§7).
    pub rd_max_repeats: u32,
    /// The house split episodes draw from, by name; empty means every house (§2).
    pub houses: Vec<String>,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            num_requirements: 3,
            p_user_start_with_robot: 0.5,
            p_hear_same_room: 0.9,
            p_hear_other_room: 0.2,
            p_feedback_flip: 0.1,
            p_nav_success: 0.9,
            p_user_follow_noise: 0.05,
            p_user_follow_unguided: 0.5,
            p_user_wander: 0.05,
            max_steps: 50,
            rd_max_repeats: 2,
            houses: Vec::new(),
        }
    }
}

/// Most steps an episode may be configured to last.
pub const MAX_EPISODE_STEPS: u32 = 1_000_000;

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("config file {file}: {source}")]
    Read {
        /// The file.
        file: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Not TOML of the expected shape (syntax, types, unknown keys).
    #[error("config file {file}: {message}")]
    Parse {
        /// The file.
        file: String,
        /// The parser's message, with line and column.
        message: String,
    },
    /// A field is out of its range.
    #[error("{file}: field `{field}`: {message}")]
    Invalid {
        /// The file, or `<built-in>` for the defaults.
        file: String,
        /// The field.
        field: String,
        /// What is wrong.
        message: String,
    },
}

impl EnvConfig {
    /// Reads an environment config TOML file (top-level keys are this
    /// struct's fields; missing ones take their defaults) and validates it.
    pub fn load(path: &Path) -> Result<EnvConfig, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            file: file.clone(),
            source,
        })?;
        EnvConfig::from_toml_str(&text, &file)
    }

    /// Parses and validates config TOML; `file` names it in errors.
    pub fn from_toml_str(text: &str, file: &str) -> Result<EnvConfig, ConfigError> {
        let config: EnvConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            file: file.to_owned(),
            message: e.to_string(),
        })?;
        config.validate(file)?;
        Ok(config)
    }

    /// Checks every field's range; `file` names the source in errors.
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let invalid = |field: &str, message: String| ConfigError::Invalid {
            file: file.to_owned(),
            field: field.to_owned(),
            message,
        };
        let probabilities = [
            ("p_user_start_with_robot", self.p_user_start_with_robot),
            ("p_hear_same_room", self.p_hear_same_room),
            ("p_hear_other_room", self.p_hear_other_room),
            ("p_feedback_flip", self.p_feedback_flip),
            ("p_nav_success", self.p_nav_success),
            ("p_user_follow_noise", self.p_user_follow_noise),
            ("p_user_follow_unguided", self.p_user_follow_unguided),
            ("p_user_wander", self.p_user_wander),
        ];
        for (field, p) in probabilities {
            if !(0.0..=1.0).contains(&p) {
                return Err(invalid(
                    field,
                    format!("{p} is not a probability in [0, 1]"),
                ));
            }
        }
        if self.num_requirements == 0 {
            return Err(invalid("num_requirements", "must be at least 1".into()));
        }
        if !(1..=MAX_EPISODE_STEPS).contains(&self.max_steps) {
            return Err(invalid(
                "max_steps",
                format!("{} is not in 1..={MAX_EPISODE_STEPS}", self.max_steps),
            ));
        }
        if self.rd_max_repeats == 0 {
            return Err(invalid("rd_max_repeats", "must be at least 1".into()));
        }
        for (i, name) in self.houses.iter().enumerate() {
            if self.houses[..i].contains(name) {
                return Err(invalid(
                    "houses",
                    format!("house \"{name}\" is listed twice"),
                ));
            }
        }
        Ok(())
    }

    /// Checks the fields that depend on the domain: the requirement count
    /// fits the entities, and every house of the split exists.
    pub fn validate_for(&self, domain: &Domain, file: &str) -> Result<(), ConfigError> {
        self.validate(file)?;
        let invalid = |field: &str, message: String| ConfigError::Invalid {
            file: file.to_owned(),
            field: field.to_owned(),
            message,
        };
        if self.num_requirements > domain.num_entities() {
            return Err(invalid(
                "num_requirements",
                format!(
                    "{} is more than the {} entities of domain {}",
                    self.num_requirements,
                    domain.num_entities(),
                    domain.source
                ),
            ));
        }
        for name in &self.houses {
            if domain.house_by_name(name).is_none() {
                return Err(invalid(
                    "houses",
                    format!("\"{name}\" is not a house of domain {}", domain.source),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_specs() {
        let c = EnvConfig::from_toml_str("", "empty.toml").unwrap();
        assert_eq!(c, EnvConfig::default());
        assert_eq!(c.num_requirements, 3);
        assert_eq!(c.max_steps, 50);
        assert_eq!(c.p_user_wander, 0.05);
    }

    #[test]
    fn unknown_keys_are_rejected() {
        let e = EnvConfig::from_toml_str("p_hear = 0.5\n", "c.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("c.toml") && e.contains("p_hear"), "{e}");
    }

    #[test]
    fn ranges_are_checked() {
        for (text, field) in [
            ("p_nav_success = 1.5", "p_nav_success"),
            ("p_feedback_flip = -0.1", "p_feedback_flip"),
            ("p_user_wander = nan", "p_user_wander"),
            ("num_requirements = 0", "num_requirements"),
            ("max_steps = 0", "max_steps"),
            ("rd_max_repeats = 0", "rd_max_repeats"),
            ("houses = [\"a\", \"a\"]", "houses"),
        ] {
            let e = EnvConfig::from_toml_str(text, "c.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains(&format!("`{field}`")), "{text}: {e}");
        }
    }

    #[test]
    fn domain_dependent_fields_are_checked() {
        let d = Domain::paper();
        let c = EnvConfig {
            num_requirements: 13,
            ..EnvConfig::default()
        };
        assert!(
            c.validate_for(&d, "c.toml")
                .unwrap_err()
                .to_string()
                .contains("12 entities")
        );
        let c = EnvConfig {
            houses: vec!["nowhere".into()],
            ..EnvConfig::default()
        };
        assert!(
            c.validate_for(&d, "c.toml")
                .unwrap_err()
                .to_string()
                .contains("nowhere")
        );
    }
}
