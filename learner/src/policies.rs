//! The methods a run learns and the policies a command runs, by kind, with
//! the one table of their names: on the command line and in reports, in
//! the paper's tables, and under Fig. 3's bars.

use dialnav_common::env::eval::RulePolicy;
use dialnav_common::env::input::InputKind;
use serde::{Deserialize, Serialize};

/// Which learned method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The Joint Policy: all A actions on the joint input.
    Joint,
    /// DP+P: E + 1 dialog actions on the DP+P input, the planner navigating.
    DpP,
}

impl Method {
    /// Both methods.
    pub const ALL: [Method; 2] = [Method::Joint, Method::DpP];

    /// The command-line name (and the report's `policy`).
    pub fn name(self) -> &'static str {
        PolicyKind::Learned(self).name()
    }

    /// The policy input the method reads.
    pub fn input_kind(self) -> InputKind {
        match self {
            Method::Joint => InputKind::Joint,
            Method::DpP => InputKind::DpP,
        }
    }
}

/// A policy by kind: rule-based, or learned by a method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PolicyKind {
    /// A rule-based policy.
    Rule(RulePolicy),
    /// A learned policy of a method (from a checkpoint).
    Learned(Method),
}

impl PolicyKind {
    /// Every policy, in the order of Fig. 3's bars.
    pub const ALL: [PolicyKind; 5] = [
        PolicyKind::Rule(RulePolicy::Random),
        PolicyKind::Rule(RulePolicy::RdEl),
        PolicyKind::Rule(RulePolicy::RdSr),
        PolicyKind::Learned(Method::DpP),
        PolicyKind::Learned(Method::Joint),
    ];

    /// The command-line name, which reports carry as their `policy`.
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Rule(p) => p.name(),
            PolicyKind::Learned(Method::Joint) => "joint",
            PolicyKind::Learned(Method::DpP) => "dp-p",
        }
    }

    /// The name in the paper's tables.
    pub fn paper_name(self) -> &'static str {
        match self {
            PolicyKind::Rule(p) => p.paper_name(),
            PolicyKind::Learned(Method::Joint) => "Joint Policy",
            PolicyKind::Learned(Method::DpP) => "DP+P",
        }
    }

    /// The name under Fig. 3's bar.
    pub fn short_name(self) -> &'static str {
        match self {
            PolicyKind::Rule(RulePolicy::Random) => "Random",
            PolicyKind::Rule(RulePolicy::RdEl) => "RD+P (EL)",
            PolicyKind::Rule(RulePolicy::RdSr) => "RD+P (SR)",
            PolicyKind::Learned(Method::DpP) => "DP+P",
            PolicyKind::Learned(Method::Joint) => "Joint",
        }
    }

    /// The policy a report's `policy` names.
    pub fn from_name(name: &str) -> Option<PolicyKind> {
        PolicyKind::ALL.into_iter().find(|p| p.name() == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_distinct_and_read_back() {
        let names: std::collections::BTreeSet<&str> =
            PolicyKind::ALL.iter().map(|p| p.name()).collect();
        assert_eq!(names.len(), PolicyKind::ALL.len());
        for p in PolicyKind::ALL {
            assert_eq!(PolicyKind::from_name(p.name()), Some(p));
        }
        assert_eq!(PolicyKind::from_name("rd-el-mean"), None);
        for m in Method::ALL {
            assert!(PolicyKind::ALL.contains(&PolicyKind::Learned(m)));
        }
        for r in RulePolicy::ALL {
            assert!(PolicyKind::ALL.contains(&PolicyKind::Rule(r)));
        }
    }
}
