//! The domain file (ENV_SPEC §1): rooms, slots, houses, and the loader that
//! enforces every rule of the schema.
//!
//! Loading is parse, then validate: the TOML is read into raw serde structs
//! (unknown keys rejected), then every rule is checked and each violation is
//! reported with the file, the house and the field. Only a fully valid file
//! becomes a [`Domain`], whose ids are indices and whose houses carry their
//! precomputed shortest-path tables.

use std::collections::{HashMap, HashSet, VecDeque};
use std::fmt;
use std::path::{Path, PathBuf};

use indexmap::IndexMap;
use serde::Deserialize;

use crate::env::ids::{EntityId, HouseId, RoomId};

/// The one schema version this loader reads.
pub const SCHEMA_VERSION: u32 = 1;
/// Most entities a domain may have (the simulator keeps sets of entities as
/// 64-bit masks).
pub const MAX_ENTITIES: usize = 64;
/// Most rooms a domain may have.
pub const MAX_ROOMS: usize = 32;
/// Most values one slot may have.
pub const MAX_VALUES: usize = 255;
/// Most houses a domain may have (a [`HouseId`] is a `u16`).
pub const MAX_HOUSES: usize = 1 << 16;

// Every index under a limit fits its id (rooms also leave `u8::MAX` free as
// the "unreachable" hop count).
const _: () = assert!(MAX_ROOMS < u8::MAX as usize);
const _: () = assert!(MAX_ENTITIES <= u8::MAX as usize + 1);
const _: () = assert!(MAX_VALUES <= u8::MAX as usize + 1);
const _: () = assert!(MAX_HOUSES <= u16::MAX as usize + 1);

/// The paper's real-estate domain, shipped with the crate (ENV_SPEC §1).
pub const PAPER_DOMAIN_TOML: &str = include_str!("../../data/real_estate.toml");
/// The name under which the embedded paper domain reports errors.
pub const PAPER_DOMAIN_NAME: &str = "common/data/real_estate.toml";

/// One (room, slot) pair the robot can inform about.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entity {
    /// The room the slot belongs to.
    pub room: RoomId,
    /// The slot's name, e.g. `view`.
    pub slot: String,
    /// The slot's value set, in file order.
    pub values: Vec<String>,
}

/// One house: its topology and its value for every entity.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct House {
    /// The house's unique name.
    pub name: String,
    /// Undirected edges as written in the file.
    pub edges: Vec<(RoomId, RoomId)>,
    /// `adjacent[r]`: the rooms adjacent to `r`, ascending.
    pub adjacent: Vec<Vec<RoomId>>,
    /// `values[e]`: the index, in `entities[e].values`, of this house's value.
    pub values: Vec<u8>,
    /// `next_hop[from * N + to]`: the first room on a shortest path from
    /// `from` to `to`, ties broken by the lowest room index; `from` itself
    /// when `from == to`.
    next_hop: Vec<RoomId>,
    /// `distance[from * N + to]`: hops on a shortest path.
    distance: Vec<u8>,
}

impl House {
    /// The first room on a shortest path from `from` to `to` (ENV_SPEC §4,
    /// ties: the lowest room index).
    #[inline]
    pub fn next_hop(&self, from: RoomId, to: RoomId) -> RoomId {
        self.next_hop[from.index() * self.adjacent.len() + to.index()]
    }

    /// The number of edges on a shortest path from `from` to `to`.
    #[inline]
    pub fn distance(&self, from: RoomId, to: RoomId) -> usize {
        usize::from(self.distance[from.index() * self.adjacent.len() + to.index()])
    }
}

/// A validated domain: everything the simulator needs, indexed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Domain {
    /// Where the domain came from (a path, or the embedded name).
    pub source: String,
    /// Room names; the order fixes room indices.
    pub rooms: Vec<String>,
    /// Where the robot starts.
    pub entrance: RoomId,
    /// Entities, room by room in `rooms` order, slots in file order.
    pub entities: Vec<Entity>,
    /// `room_entities[r]`: the entities of room `r`, a contiguous index range.
    pub room_entities: Vec<std::ops::Range<usize>>,
    /// The houses, in file order.
    pub houses: Vec<House>,
}

impl Domain {
    /// The paper's domain, embedded in the binary.
    pub fn paper() -> Domain {
        Domain::from_toml_str(PAPER_DOMAIN_TOML, PAPER_DOMAIN_NAME)
            .expect("the embedded paper domain is valid (tested)")
    }

    /// Loads and validates a domain file.
    pub fn load(path: &Path) -> Result<Domain, DomainError> {
        let text = std::fs::read_to_string(path).map_err(|source| DomainError::Read {
            file: path.to_path_buf(),
            source,
        })?;
        Domain::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and validates domain TOML; `source` names it in errors.
    pub fn from_toml_str(text: &str, source: &str) -> Result<Domain, DomainError> {
        let raw: RawDomain = toml::from_str(text).map_err(|e| DomainError::Parse {
            file: PathBuf::from(source),
            message: e.to_string(),
        })?;
        validate(raw, source)
    }

    /// N, the number of rooms.
    pub fn num_rooms(&self) -> usize {
        self.rooms.len()
    }

    /// E, the number of entities.
    pub fn num_entities(&self) -> usize {
        self.entities.len()
    }

    /// The room an entity belongs to.
    #[inline]
    pub fn entity_room(&self, e: EntityId) -> RoomId {
        self.entities[e.index()].room
    }

    /// A room's name.
    pub fn room_name(&self, r: RoomId) -> &str {
        &self.rooms[r.index()]
    }

    /// A house by id.
    pub fn house(&self, h: HouseId) -> &House {
        &self.houses[h.index()]
    }

    /// The id of the house with this name, if any.
    pub fn house_by_name(&self, name: &str) -> Option<HouseId> {
        self.houses
            .iter()
            .position(|h| h.name == name)
            .map(HouseId::from_index)
    }

    /// The value name of entity `e` in house `h`.
    pub fn value_name(&self, h: HouseId, e: EntityId) -> &str {
        let entity = &self.entities[e.index()];
        &entity.values[usize::from(self.house(h).values[e.index()])]
    }
}

/// Where a rule was broken and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Violation {
    /// The house concerned, if the rule is about one.
    pub house: Option<String>,
    /// The field, as a TOML path (`houses[2].values.kitchen.view`).
    pub field: String,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for Violation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.house {
            Some(h) => write!(f, "house \"{h}\": field `{}`: {}", self.field, self.message),
            None => write!(f, "field `{}`: {}", self.field, self.message),
        }
    }
}

/// Why a domain file was refused.
#[derive(Debug, thiserror::Error)]
pub enum DomainError {
    /// The file could not be read.
    #[error("domain file {}: {source}", file.display())]
    Read {
        /// The file.
        file: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not TOML of the domain schema (syntax, types, missing or
    /// unknown keys).
    #[error("domain file {}: {message}", file.display())]
    Parse {
        /// The file.
        file: PathBuf,
        /// The parser's message, with line and column.
        message: String,
    },
    /// The file parsed but breaks rules of ENV_SPEC §1.
    #[error("domain file {}: {} rule violation(s):\n{}", file.display(), violations.len(), list(violations))]
    Invalid {
        /// The file.
        file: PathBuf,
        /// Every violation found, in file order.
        violations: Vec<Violation>,
    },
}

fn list(violations: &[Violation]) -> String {
    violations
        .iter()
        .map(|v| format!("  - {v}"))
        .collect::<Vec<_>>()
        .join("\n")
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDomain {
    schema_version: u32,
    entrance: String,
    rooms: Vec<String>,
    slots: IndexMap<String, IndexMap<String, Vec<String>>>,
    houses: Vec<RawHouse>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawHouse {
    name: String,
    edges: Vec<[String; 2]>,
    values: IndexMap<String, IndexMap<String, String>>,
}

/// Collects violations while validating.
struct Report(Vec<Violation>);

impl Report {
    fn add(&mut self, house: Option<&str>, field: impl Into<String>, message: impl Into<String>) {
        self.0.push(Violation {
            house: house.map(str::to_owned),
            field: field.into(),
            message: message.into(),
        });
    }
}

/// A name used in dialog acts: non-empty, no `-` (the act separator), no
/// whitespace.
fn check_name(report: &mut Report, house: Option<&str>, field: &str, name: &str) {
    if name.is_empty() {
        report.add(house, field, "must not be empty");
    } else if name.contains('-') || name.chars().any(char::is_whitespace) {
        report.add(
            house,
            field,
            format!("\"{name}\" must not contain '-' or whitespace (it appears in dialog acts such as inform-room-slot-value)"),
        );
    }
}

fn validate(raw: RawDomain, source: &str) -> Result<Domain, DomainError> {
    let mut report = Report(Vec::new());
    if raw.schema_version != SCHEMA_VERSION {
        report.add(
            None,
            "schema_version",
            format!(
                "is {}, this loader reads {SCHEMA_VERSION}",
                raw.schema_version
            ),
        );
    }

    // Rooms.
    if raw.rooms.is_empty() {
        report.add(None, "rooms", "must list at least one room");
    }
    // Past a count limit the ids do not fit their integer types (and the
    // per-house tables grow as N²): stop here, with what was found so far.
    if !within_limits(&mut report, &raw) {
        return Err(DomainError::Invalid {
            file: PathBuf::from(source),
            violations: report.0,
        });
    }
    let mut room_index: HashMap<&str, RoomId> = HashMap::new();
    for (i, name) in raw.rooms.iter().enumerate() {
        check_name(&mut report, None, &format!("rooms[{i}]"), name);
        if room_index.insert(name, RoomId::from_index(i)).is_some() {
            report.add(
                None,
                format!("rooms[{i}]"),
                format!("room \"{name}\" is listed twice"),
            );
        }
    }
    let entrance = room_index.get(raw.entrance.as_str()).copied();
    if entrance.is_none() {
        report.add(
            None,
            "entrance",
            format!("\"{}\" is not one of `rooms`", raw.entrance),
        );
    }

    // Slots and entities.
    for room in raw.slots.keys() {
        if !room_index.contains_key(room.as_str()) {
            report.add(
                None,
                format!("slots.{room}"),
                format!("\"{room}\" is not one of `rooms`"),
            );
        }
    }
    let mut entities = Vec::new();
    let mut room_entities = Vec::new();
    for (r, room) in raw.rooms.iter().enumerate() {
        let start = entities.len();
        match raw.slots.get(room) {
            None => report.add(
                None,
                format!("slots.{room}"),
                "missing: every room needs at least one slot",
            ),
            Some(slots) if slots.is_empty() => report.add(
                None,
                format!("slots.{room}"),
                "every room needs at least one slot",
            ),
            Some(slots) => {
                for (slot, values) in slots {
                    let field = format!("slots.{room}.{slot}");
                    check_name(&mut report, None, &field, slot);
                    if values.len() < 2 {
                        report.add(
                            None,
                            &field,
                            format!(
                                "has {} value(s), every slot needs at least two",
                                values.len()
                            ),
                        );
                    }
                    let mut seen = HashSet::new();
                    for (k, v) in values.iter().enumerate() {
                        check_name(&mut report, None, &format!("{field}[{k}]"), v);
                        if !seen.insert(v) {
                            report.add(
                                None,
                                format!("{field}[{k}]"),
                                format!("value \"{v}\" is listed twice"),
                            );
                        }
                    }
                    entities.push(Entity {
                        room: RoomId::from_index(r),
                        slot: slot.clone(),
                        values: values.clone(),
                    });
                }
            }
        }
        room_entities.push(start..entities.len());
    }

    // Houses.
    if raw.houses.is_empty() {
        report.add(None, "houses", "must list at least one house");
    }
    let n = raw.rooms.len();
    let mut house_names = HashSet::new();
    let mut houses = Vec::new();
    for (i, rh) in raw.houses.iter().enumerate() {
        let hname = Some(rh.name.as_str());
        let prefix = format!("houses[{i}]");
        if rh.name.is_empty() {
            report.add(hname, format!("{prefix}.name"), "must not be empty");
        }
        if !house_names.insert(rh.name.as_str()) {
            report.add(
                hname,
                format!("{prefix}.name"),
                format!("house name \"{}\" is used twice", rh.name),
            );
        }

        // Edges and connectivity.
        let mut edges = Vec::new();
        let mut adjacent = vec![Vec::new(); n];
        let mut edge_set = HashSet::new();
        for (k, [a, b]) in rh.edges.iter().enumerate() {
            let field = format!("{prefix}.edges[{k}]");
            let (Some(&ra), Some(&rb)) = (room_index.get(a.as_str()), room_index.get(b.as_str()))
            else {
                for end in [a, b] {
                    if !room_index.contains_key(end.as_str()) {
                        report.add(hname, &field, format!("\"{end}\" is not one of `rooms`"));
                    }
                }
                continue;
            };
            if ra == rb {
                report.add(hname, &field, format!("an edge from \"{a}\" to itself"));
                continue;
            }
            if !edge_set.insert((ra.min(rb), ra.max(rb))) {
                report.add(
                    hname,
                    &field,
                    format!("edge \"{a}\" – \"{b}\" is listed twice"),
                );
                continue;
            }
            edges.push((ra, rb));
            adjacent[ra.index()].push(rb);
            adjacent[rb.index()].push(ra);
        }
        for list in &mut adjacent {
            list.sort();
        }
        let distance = all_pairs_hops(&adjacent);
        if n > 0 {
            let unreachable: Vec<&str> = (0..n)
                .filter(|&r| distance[r] == u8::MAX)
                .map(|r| raw.rooms[r].as_str())
                .collect();
            if !unreachable.is_empty() {
                report.add(
                    hname,
                    format!("{prefix}.edges"),
                    format!(
                        "the graph is not connected: {} cannot be reached from \"{}\"",
                        unreachable.join(", "),
                        raw.rooms[0]
                    ),
                );
            }
        }

        // Values.
        for room in rh.values.keys() {
            if !room_index.contains_key(room.as_str()) {
                report.add(
                    hname,
                    format!("{prefix}.values.{room}"),
                    format!("\"{room}\" is not one of `rooms`"),
                );
            }
        }
        let mut values = Vec::with_capacity(entities.len());
        for entity in &entities {
            let room = &raw.rooms[entity.room.index()];
            let field = format!("{prefix}.values.{room}.{}", entity.slot);
            match rh.values.get(room).and_then(|m| m.get(&entity.slot)) {
                None => report.add(
                    hname,
                    &field,
                    "missing: every house assigns a value to every slot",
                ),
                Some(v) => match entity.values.iter().position(|x| x == v) {
                    Some(k) => values.push(u8::try_from(k).unwrap_or(u8::MAX)),
                    None => report.add(
                        hname,
                        &field,
                        format!(
                            "\"{v}\" is not a listed value (one of {})",
                            entity.values.join(", ")
                        ),
                    ),
                },
            }
        }
        for (room, slots) in &rh.values {
            let Some(listed) = raw.slots.get(room) else {
                continue;
            };
            for slot in slots.keys() {
                if !listed.contains_key(slot) {
                    report.add(
                        hname,
                        format!("{prefix}.values.{room}.{slot}"),
                        format!("\"{slot}\" is not a slot of room \"{room}\""),
                    );
                }
            }
        }

        let next_hop = next_hops(&adjacent, &distance);
        houses.push(House {
            name: rh.name.clone(),
            edges,
            adjacent,
            values,
            next_hop,
            distance,
        });
    }

    match entrance {
        Some(entrance) if report.0.is_empty() => Ok(Domain {
            source: source.to_owned(),
            rooms: raw.rooms,
            entrance,
            entities,
            room_entities,
            houses,
        }),
        _ => Err(DomainError::Invalid {
            file: PathBuf::from(source),
            violations: report.0,
        }),
    }
}

/// The count limits: rooms, values per slot, entities, houses. Reports each
/// one exceeded; `true` when none is.
fn within_limits(report: &mut Report, raw: &RawDomain) -> bool {
    let before = report.0.len();
    if raw.rooms.len() > MAX_ROOMS {
        report.add(
            None,
            "rooms",
            format!(
                "{} rooms, at most {MAX_ROOMS} are supported",
                raw.rooms.len()
            ),
        );
    }
    for (room, slots) in &raw.slots {
        for (slot, values) in slots {
            if values.len() > MAX_VALUES {
                report.add(
                    None,
                    format!("slots.{room}.{slot}"),
                    format!(
                        "has {} values, at most {MAX_VALUES} are supported",
                        values.len()
                    ),
                );
            }
        }
    }
    // Entities are the slots of listed rooms, as `validate` builds them.
    let entities: usize = raw
        .rooms
        .iter()
        .filter_map(|room| raw.slots.get(room))
        .map(IndexMap::len)
        .sum();
    if entities > MAX_ENTITIES {
        report.add(
            None,
            "slots",
            format!("{entities} entities, at most {MAX_ENTITIES} are supported"),
        );
    }
    if raw.houses.len() > MAX_HOUSES {
        report.add(
            None,
            "houses",
            format!(
                "{} houses, at most {MAX_HOUSES} are supported",
                raw.houses.len()
            ),
        );
    }
    report.0.len() == before
}

/// Breadth-first hop counts between all pairs; `u8::MAX` where unreachable.
fn all_pairs_hops(adjacent: &[Vec<RoomId>]) -> Vec<u8> {
    let n = adjacent.len();
    let mut distance = vec![u8::MAX; n * n];
    for from in 0..n {
        let row = &mut distance[from * n..(from + 1) * n];
        row[from] = 0;
        let mut queue = VecDeque::from([from]);
        while let Some(r) = queue.pop_front() {
            for next in &adjacent[r] {
                if row[next.index()] == u8::MAX {
                    row[next.index()] = row[r] + 1;
                    queue.push_back(next.index());
                }
            }
        }
    }
    distance
}

/// The first hop of a shortest path for every (from, to): the lowest-index
/// neighbour of `from` that is one hop closer to `to`.
fn next_hops(adjacent: &[Vec<RoomId>], distance: &[u8]) -> Vec<RoomId> {
    let n = adjacent.len();
    let mut next = Vec::with_capacity(n * n);
    for from in 0..n {
        for to in 0..n {
            let d = distance[from * n + to];
            let hop = if from == to || d == u8::MAX {
                RoomId::from_index(from)
            } else {
                // `adjacent` is sorted, so the first match is the lowest index.
                adjacent[from]
                    .iter()
                    .copied()
                    .find(|nb| distance[nb.index() * n + to] == d - 1)
                    .unwrap_or(RoomId::from_index(from))
            };
            next.push(hop);
        }
    }
    next
}

#[cfg(test)]
mod tests {
    use super::*;

    fn violations(text: &str) -> Vec<Violation> {
        match Domain::from_toml_str(text, "broken.toml") {
            Err(DomainError::Invalid { violations, .. }) => violations,
            other => panic!("expected rule violations, got {other:?}"),
        }
    }

    fn parse_error(text: &str) -> String {
        match Domain::from_toml_str(text, "broken.toml") {
            Err(e @ DomainError::Parse { .. }) => e.to_string(),
            other => panic!("expected a parse error, got {other:?}"),
        }
    }

    /// A valid two-room domain to break one rule at a time.
    const BASE: &str = r#"
schema_version = 1
entrance = "hall"
rooms = ["hall", "den"]
[slots.hall]
view = ["wide", "narrow"]
[slots.den]
size = ["big", "small"]
[[houses]]
name = "h1"
edges = [["hall", "den"]]
[houses.values.hall]
view = "wide"
[houses.values.den]
size = "small"
"#;

    fn has(vs: &[Violation], house: Option<&str>, field: &str, needle: &str) -> bool {
        vs.iter()
            .any(|v| v.house.as_deref() == house && v.field == field && v.message.contains(needle))
    }

    #[test]
    fn paper_domain_has_the_papers_shape() {
        let d = Domain::paper();
        assert_eq!(d.num_rooms(), 3);
        assert_eq!(d.num_entities(), 12);
        assert!(d.entities.iter().all(|e| e.values.len() == 3));
        assert_eq!(d.houses.len(), 10);
        assert_eq!(d.rooms[d.entrance.index()], "livingroom");
        let mut values: Vec<_> = d.houses.iter().map(|h| h.values.clone()).collect();
        values.sort();
        values.dedup();
        assert_eq!(values.len(), 10, "houses differ in their values");
        let mut topologies: Vec<_> = d.houses.iter().map(|h| h.adjacent.clone()).collect();
        topologies.sort();
        topologies.dedup();
        assert!(
            topologies.len() > 1,
            "at least one house differs in topology"
        );
    }

    #[test]
    fn base_is_valid() {
        let d = Domain::from_toml_str(BASE, "base.toml").unwrap();
        assert_eq!(d.num_entities(), 2);
        assert_eq!(
            d.value_name(HouseId::from_index(0), EntityId::from_index(1)),
            "small"
        );
    }

    #[test]
    fn room_without_slots_is_refused() {
        let text = BASE.replace(
            "[slots.den]\nsize = [\"big\", \"small\"]\n",
            "[slots.den]\n",
        );
        let vs = violations(&text);
        assert!(has(&vs, None, "slots.den", "at least one slot"), "{vs:?}");
        let text = BASE.replace("[slots.den]\nsize = [\"big\", \"small\"]\n", "");
        assert!(has(&violations(&text), None, "slots.den", "missing"));
    }

    #[test]
    fn slot_with_one_value_is_refused() {
        let text = BASE.replace("view = [\"wide\", \"narrow\"]", "view = [\"wide\"]");
        assert!(has(
            &violations(&text),
            None,
            "slots.hall.view",
            "at least two"
        ));
    }

    #[test]
    fn house_value_must_be_listed() {
        let text = BASE.replace("view = \"wide\"", "view = \"huge\"");
        assert!(has(
            &violations(&text),
            Some("h1"),
            "houses[0].values.hall.view",
            "not a listed value"
        ));
    }

    #[test]
    fn house_must_assign_every_slot() {
        let text = BASE.replace("size = \"small\"\n", "");
        assert!(has(
            &violations(&text),
            Some("h1"),
            "houses[0].values.den.size",
            "missing"
        ));
    }

    #[test]
    fn house_must_not_assign_unknown_slots_or_rooms() {
        let text = BASE.replace("size = \"small\"\n", "size = \"small\"\ncolour = \"red\"\n");
        assert!(has(
            &violations(&text),
            Some("h1"),
            "houses[0].values.den.colour",
            "not a slot"
        ));
        let text = format!("{BASE}[houses.values.attic]\nx = \"y\"\n");
        assert!(has(
            &violations(&text),
            Some("h1"),
            "houses[0].values.attic",
            "not one of `rooms`"
        ));
    }

    #[test]
    fn disconnected_house_is_refused() {
        let text = BASE.replace("edges = [[\"hall\", \"den\"]]", "edges = []");
        assert!(has(
            &violations(&text),
            Some("h1"),
            "houses[0].edges",
            "not connected"
        ));
    }

    #[test]
    fn edges_use_only_listed_rooms() {
        let text = BASE.replace(
            "edges = [[\"hall\", \"den\"]]",
            "edges = [[\"hall\", \"den\"], [\"den\", \"attic\"]]",
        );
        assert!(has(
            &violations(&text),
            Some("h1"),
            "houses[0].edges[1]",
            "\"attic\" is not one of `rooms`"
        ));
        let text = BASE.replace(
            "edges = [[\"hall\", \"den\"]]",
            "edges = [[\"hall\", \"den\"], [\"den\", \"den\"]]",
        );
        assert!(has(
            &violations(&text),
            Some("h1"),
            "houses[0].edges[1]",
            "itself"
        ));
    }

    #[test]
    fn names_are_unique() {
        let text = BASE.replace(
            "rooms = [\"hall\", \"den\"]",
            "rooms = [\"hall\", \"den\", \"hall\"]",
        );
        assert!(has(&violations(&text), None, "rooms[2]", "listed twice"));
        let second = &BASE[BASE.find("[[houses]]").unwrap()..];
        let text = format!("{BASE}{second}");
        assert!(has(
            &violations(&text),
            Some("h1"),
            "houses[1].name",
            "used twice"
        ));
        let text = BASE.replace("[\"wide\", \"narrow\"]", "[\"wide\", \"wide\"]");
        assert!(has(
            &violations(&text),
            None,
            "slots.hall.view[1]",
            "listed twice"
        ));
    }

    #[test]
    fn entrance_must_be_a_room() {
        let text = BASE.replace("entrance = \"hall\"", "entrance = \"porch\"");
        assert!(has(
            &violations(&text),
            None,
            "entrance",
            "not one of `rooms`"
        ));
    }

    #[test]
    fn names_must_fit_the_act_format() {
        let text = BASE.replace("\"narrow\"", "\"very-narrow\"");
        assert!(has(&violations(&text), None, "slots.hall.view[1]", "'-'"));
    }

    #[test]
    fn schema_version_is_checked() {
        let text = BASE.replace("schema_version = 1", "schema_version = 2");
        assert!(has(&violations(&text), None, "schema_version", "reads 1"));
    }

    #[test]
    fn all_violations_are_reported_at_once() {
        let text = BASE
            .replace("view = \"wide\"", "view = \"huge\"")
            .replace("edges = [[\"hall\", \"den\"]]", "edges = []");
        assert_eq!(violations(&text).len(), 2);
    }

    #[test]
    fn unknown_and_missing_keys_are_parse_errors_naming_the_file() {
        let e = parse_error(&format!("colour = 1\n{BASE}"));
        assert!(e.contains("broken.toml") && e.contains("colour"), "{e}");
        let e = parse_error("schema_version = 1\nrooms = [\"a\"]\n");
        assert!(e.contains("broken.toml") && e.contains("entrance"), "{e}");
    }

    #[test]
    fn error_message_names_file_house_and_field() {
        let text = BASE.replace("view = \"wide\"", "view = \"huge\"");
        let e = Domain::from_toml_str(&text, "broken.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("broken.toml")
                && e.contains("house \"h1\"")
                && e.contains("houses[0].values.hall.view"),
            "{e}"
        );
    }

    /// A domain of `rooms` rooms in a chain, `slots` slots per room with
    /// `values` values each, and `houses` houses: valid unless a count is
    /// over its limit.
    fn generated(rooms: usize, slots: usize, values: usize, houses: usize) -> String {
        let join = |items: Vec<String>| items.join(", ");
        let mut t = format!(
            "schema_version = 1\nentrance = \"r0\"\nrooms = [{}]\n",
            join((0..rooms).map(|r| format!("\"r{r}\"")).collect())
        );
        let listed = join((0..values).map(|v| format!("\"v{v}\"")).collect());
        for r in 0..rooms {
            t += &format!("[slots.r{r}]\n");
            for s in 0..slots {
                t += &format!("s{s} = [{listed}]\n");
            }
        }
        let edges = join(
            (1..rooms)
                .map(|r| format!("[\"r{}\", \"r{r}\"]", r - 1))
                .collect(),
        );
        let room_values = join((0..slots).map(|s| format!("s{s} = \"v0\"")).collect());
        let assigned = join(
            (0..rooms)
                .map(|r| format!("r{r} = {{ {room_values} }}"))
                .collect(),
        );
        for h in 0..houses {
            t += &format!(
                "[[houses]]\nname = \"h{h}\"\nedges = [{edges}]\nvalues = {{ {assigned} }}\n"
            );
        }
        t
    }

    #[test]
    fn generated_domains_within_the_limits_load() {
        let d = Domain::from_toml_str(&generated(MAX_ROOMS, 2, 3, 2), "gen.toml").unwrap();
        assert_eq!(d.num_rooms(), MAX_ROOMS);
        assert_eq!(d.num_entities(), MAX_ENTITIES);
        let d = Domain::from_toml_str(&generated(2, 1, MAX_VALUES, 1), "gen.toml").unwrap();
        assert_eq!(d.entities[0].values.len(), MAX_VALUES);
    }

    #[test]
    fn too_many_rooms_is_a_violation_not_a_panic() {
        // 300 rooms do not fit a `RoomId` (u8): the loader must stop before
        // building ids, and still report what it found before.
        let text = generated(300, 1, 2, 1).replace("schema_version = 1", "schema_version = 2");
        let vs = violations(&text);
        assert!(
            has(&vs, None, "rooms", "300 rooms, at most 32 are supported"),
            "{vs:?}"
        );
        assert!(has(&vs, None, "schema_version", "reads 1"), "{vs:?}");
        let e = Domain::from_toml_str(&text, "big.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("big.toml") && e.contains("at most 32"), "{e}");
        // Just over the limit, and far over it.
        assert!(has(
            &violations(&generated(MAX_ROOMS + 1, 1, 2, 1)),
            None,
            "rooms",
            "at most 32"
        ));
        assert!(has(
            &violations(&generated(1000, 1, 2, 1)),
            None,
            "rooms",
            "1000 rooms"
        ));
    }

    #[test]
    fn too_many_entities_is_a_violation_not_a_panic() {
        let vs = violations(&generated(2, 33, 2, 1));
        assert!(
            has(&vs, None, "slots", "66 entities, at most 64 are supported"),
            "{vs:?}"
        );
        // More entities than an `EntityId` (u8) holds.
        let vs = violations(&generated(4, 70, 2, 1));
        assert!(has(&vs, None, "slots", "280 entities"), "{vs:?}");
    }

    #[test]
    fn too_many_values_is_a_violation_not_a_panic() {
        let vs = violations(&generated(2, 1, 300, 1));
        assert!(
            has(
                &vs,
                None,
                "slots.r0.s0",
                "has 300 values, at most 255 are supported"
            ),
            "{vs:?}"
        );
        assert!(has(
            &violations(&generated(1, 1, MAX_VALUES + 1, 1)),
            None,
            "slots.r0.s0",
            "at most 255"
        ));
    }

    #[test]
    fn too_many_houses_is_a_violation() {
        // More houses than a `HouseId` (u16) holds would panic in `Sim::new`.
        // (Not `violations`: its message on failure would print every house.)
        let Err(DomainError::Invalid { violations: vs, .. }) =
            Domain::from_toml_str(&generated(1, 1, 2, MAX_HOUSES + 1), "many.toml")
        else {
            panic!("65537 houses were not refused");
        };
        assert!(
            has(
                &vs,
                None,
                "houses",
                "65537 houses, at most 65536 are supported"
            ),
            "{vs:?}"
        );
    }

    #[test]
    fn shortest_paths_break_ties_by_lowest_index() {
        // A 4-cycle a-b-d-c-a: from a to d both b (1) and c (2) are first hops.
        let text = r#"
schema_version = 1
entrance = "a"
rooms = ["a", "b", "c", "d"]
[slots.a]
s = ["x", "y"]
[slots.b]
s = ["x", "y"]
[slots.c]
s = ["x", "y"]
[slots.d]
s = ["x", "y"]
[[houses]]
name = "ring"
edges = [["a", "c"], ["c", "d"], ["d", "b"], ["b", "a"]]
[houses.values.a]
s = "x"
[houses.values.b]
s = "x"
[houses.values.c]
s = "x"
[houses.values.d]
s = "x"
"#;
        let d = Domain::from_toml_str(text, "ring.toml").unwrap();
        let h = &d.houses[0];
        let r = RoomId::from_index;
        assert_eq!(h.next_hop(r(0), r(3)), r(1));
        assert_eq!(h.next_hop(r(3), r(0)), r(1));
        assert_eq!(h.next_hop(r(0), r(2)), r(2));
        assert_eq!(h.distance(r(0), r(3)), 2);
        assert_eq!(h.next_hop(r(2), r(2)), r(2));
    }
}
