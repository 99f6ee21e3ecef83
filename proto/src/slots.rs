//! Env slots on the wire (sync mode): a [`SlotGroup`] (`Trajectory.slots`)
//! and an actor's assignment, the [`HeldGroup`]s it holds
//! (`JoinResponse.assignment` and the weights stream's `SlotAssignment`).
//! An assignment is read only as a whole: every group non-empty, inside
//! the run's slots and disjoint from the others.

use dialnav_common::agent::rollout::{HeldGroup, PolicyVersion};
use dialnav_common::env::seeds::SlotGroup;

use crate::{Rejection, WireCode, WireError, pb};

/// A slot group on the wire.
pub fn slot_group_to_wire(g: SlotGroup) -> pb::SlotGroup {
    pb::SlotGroup {
        first_slot: g.first as u32,
        num_envs: g.count as u32,
        generation: g.generation,
    }
}

/// A slot group from the wire, as it stands (the learner checks that the
/// actor holds it; `num_envs` at least 1).
pub fn slot_group_from_wire(g: &pb::SlotGroup, field: &str) -> Result<SlotGroup, WireError> {
    if g.num_envs == 0 {
        return Err(WireError::new(
            WireCode::InvalidArgument,
            Rejection::Shape,
            format!("{field}.num_envs"),
            "0: a group holds at least one slot",
        ));
    }
    Ok(SlotGroup {
        first: g.first_slot as usize,
        count: g.num_envs as usize,
        generation: g.generation,
    })
}

/// An actor's groups on the wire.
pub fn assignment_to_wire(held: &[HeldGroup]) -> pb::SlotAssignment {
    pb::SlotAssignment {
        groups: held
            .iter()
            .map(|h| pb::HeldGroup {
                group: Some(slot_group_to_wire(h.group)),
                from_version: h.from.0,
            })
            .collect(),
    }
}

/// An actor's groups from the wire, in slot order: each group non-empty,
/// within `env_slots` and disjoint from the others.
pub fn assignment_from_wire(
    a: &pb::SlotAssignment,
    env_slots: usize,
    field: &str,
) -> Result<Vec<HeldGroup>, WireError> {
    let invalid = |what: String| {
        WireError::new(
            WireCode::InvalidArgument,
            Rejection::Shape,
            format!("{field}.groups"),
            what,
        )
    };
    let mut held = Vec::with_capacity(a.groups.len());
    for h in &a.groups {
        let group = h
            .group
            .as_ref()
            .ok_or_else(|| invalid("a group without its slots".into()))?;
        let group = slot_group_from_wire(group, &format!("{field}.groups.group"))?;
        if group.first.saturating_add(group.count) > env_slots {
            return Err(invalid(format!(
                "slots {}..{} beyond the run's {env_slots}",
                group.first,
                group.first.saturating_add(group.count)
            )));
        }
        held.push(HeldGroup {
            group,
            from: PolicyVersion(h.from_version),
        });
    }
    held.sort();
    if let Some(w) = held
        .windows(2)
        .find(|w| w[0].group.first + w[0].group.count > w[1].group.first)
    {
        return Err(invalid(format!(
            "groups at slots {} and {} overlap",
            w[0].group.first, w[1].group.first
        )));
    }
    Ok(held)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn held(first: usize, count: usize, generation: u64, from: u64) -> HeldGroup {
        HeldGroup {
            group: SlotGroup {
                first,
                count,
                generation,
            },
            from: PolicyVersion(from),
        }
    }

    #[test]
    fn an_assignment_round_trips_in_slot_order() {
        let a = [held(8, 8, 1, 4), held(0, 8, 0, 3)];
        let back = assignment_from_wire(&assignment_to_wire(&a), 16, "SlotAssignment").unwrap();
        assert_eq!(back, vec![a[1], a[0]]);
        assert_eq!(
            assignment_from_wire(&assignment_to_wire(&[]), 16, "SlotAssignment").unwrap(),
            vec![]
        );
    }

    #[test]
    fn an_unusable_assignment_names_its_field() {
        let cases: [(&[HeldGroup], &str); 3] = [
            (&[held(0, 8, 0, 0), held(4, 8, 0, 0)], "overlap"),
            (&[held(12, 8, 0, 0)], "beyond the run's 16"),
            (&[held(3, 0, 0, 0)], "at least one slot"),
        ];
        for (groups, says) in cases {
            let e =
                assignment_from_wire(&assignment_to_wire(groups), 16, "JoinResponse.assignment")
                    .unwrap_err();
            assert!(e.field.starts_with("JoinResponse.assignment.groups"), "{e}");
            assert!(e.to_string().contains(says), "{e}");
        }
        let mut wire = assignment_to_wire(&[held(0, 8, 0, 0)]);
        wire.groups[0].group = None;
        assert!(assignment_from_wire(&wire, 16, "A").is_err());
    }
}
