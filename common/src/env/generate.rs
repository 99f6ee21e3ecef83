//! Generated domains: `rooms` rooms, each with `slots` slots of three
//! values, and `houses` houses whose rooms are joined in a chosen topology
//! — a file of ENV_SPEC §1's schema that the loader accepts (the generator
//! loads what it wrote before handing it out), the same for the same seed.
//! For the paper's future work: larger environments than its three rooms.
//!
//! Topologies, the entrance always room 0: `line` (a corridor of rooms),
//! `star` (every room off the entrance), `grid` (rooms in rows of
//! ⌈√N⌉, each joined to its right and lower neighbour), `random` (a random
//! spanning tree plus each other pair with probability 1/N). Houses of one
//! domain differ in their values and, but for `star`, in which room sits
//! where: the rooms after the entrance are shuffled per house.

use indexmap::IndexMap;
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Serialize;

use crate::env::domain::{
    Domain, DomainError, MAX_ENTITIES, MAX_HOUSES, MAX_ROOMS, SCHEMA_VERSION,
};

/// How a generated house's rooms are joined.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topology {
    /// A corridor: each room joined to the next.
    Line,
    /// Every room joined to the entrance.
    Star,
    /// Rows of ⌈√N⌉ rooms, each joined to its right and lower neighbour.
    Grid,
    /// A random spanning tree and each further pair with probability 1/N.
    Random,
}

/// What to generate.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GenerateSpec {
    /// Rooms per house (2..=32).
    pub rooms: usize,
    /// Slots per room (1..=8; rooms × slots at most 64 entities).
    pub slots: usize,
    /// Houses (1..=65,536).
    pub houses: usize,
    /// How each house's rooms are joined.
    pub topology: Topology,
    /// The seed: the same spec and seed give the same file.
    pub seed: u64,
}

/// Why a spec cannot be generated.
#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    /// A count outside its range.
    #[error("{field}: {message}")]
    Range {
        /// `rooms`, `slots` or `houses`.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// The generated text failed the loader (a bug of the generator).
    #[error("the generated domain does not load: {0}")]
    Invalid(#[from] DomainError),
}

/// Room names, the paper's three first; past the list, `room<k>`.
const ROOM_NAMES: [&str; 16] = [
    "livingroom",
    "kitchen",
    "bedroom",
    "bathroom",
    "study",
    "diningroom",
    "hallway",
    "nursery",
    "office",
    "laundry",
    "pantry",
    "library",
    "gym",
    "attic",
    "cellar",
    "garage",
];

/// Slots and their three values (rooms take the first `slots`).
const SLOTS: [(&str, [&str; 3]); 8] = [
    ("view", ["beautiful", "ordinary", "blocked"]),
    ("size", ["small", "medium", "large"]),
    ("floor", ["hardwood", "carpet", "tile"]),
    ("light", ["bright", "natural", "dim"]),
    ("heating", ["radiator", "underfloor", "none"]),
    ("window", ["large", "small", "none"]),
    ("noise", ["quiet", "moderate", "loud"]),
    ("storage", ["ample", "some", "little"]),
];

fn room_name(i: usize) -> String {
    ROOM_NAMES
        .get(i)
        .map_or_else(|| format!("room{i}"), |n| (*n).to_owned())
}

#[derive(Serialize)]
struct OutDomain {
    schema_version: u32,
    entrance: String,
    rooms: Vec<String>,
    slots: IndexMap<String, IndexMap<String, Vec<String>>>,
    houses: Vec<OutHouse>,
}

#[derive(Serialize)]
struct OutHouse {
    name: String,
    edges: Vec<[String; 2]>,
    values: IndexMap<String, IndexMap<String, String>>,
}

impl GenerateSpec {
    /// Checks the counts against the schema's limits.
    pub fn validate(&self) -> Result<(), GenerateError> {
        let range = |field, message: String| Err(GenerateError::Range { field, message });
        if !(2..=MAX_ROOMS).contains(&self.rooms) {
            return range("rooms", format!("{} is not in 2..={MAX_ROOMS}", self.rooms));
        }
        if !(1..=SLOTS.len()).contains(&self.slots) {
            return range(
                "slots",
                format!("{} is not in 1..={}", self.slots, SLOTS.len()),
            );
        }
        if self.rooms * self.slots > MAX_ENTITIES {
            return range(
                "slots",
                format!(
                    "{} rooms × {} slots = {} entities, more than {MAX_ENTITIES}",
                    self.rooms,
                    self.slots,
                    self.rooms * self.slots
                ),
            );
        }
        if !(1..=MAX_HOUSES).contains(&self.houses) {
            return range(
                "houses",
                format!("{} is not in 1..={MAX_HOUSES}", self.houses),
            );
        }
        Ok(())
    }

    /// The domain file's text, checked by loading it.
    pub fn generate(&self) -> Result<String, GenerateError> {
        self.validate()?;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(self.seed);
        let rooms: Vec<String> = (0..self.rooms).map(room_name).collect();
        let slots: IndexMap<String, IndexMap<String, Vec<String>>> = rooms
            .iter()
            .map(|room| {
                let slots = SLOTS[..self.slots]
                    .iter()
                    .map(|(slot, values)| {
                        (
                            (*slot).to_owned(),
                            values.iter().map(|v| (*v).to_owned()).collect(),
                        )
                    })
                    .collect();
                (room.clone(), slots)
            })
            .collect();
        let houses = (0..self.houses)
            .map(|h| OutHouse {
                name: format!("gen-{:0width$}", h + 1, width = digits(self.houses)),
                edges: edges(self.topology, self.rooms, &mut rng)
                    .into_iter()
                    .map(|(a, b)| [rooms[a].clone(), rooms[b].clone()])
                    .collect(),
                values: slots
                    .iter()
                    .map(|(room, room_slots)| {
                        let values = room_slots
                            .iter()
                            .map(|(slot, values)| {
                                (
                                    slot.clone(),
                                    values[rng.random_range(0..values.len())].clone(),
                                )
                            })
                            .collect();
                        (room.clone(), values)
                    })
                    .collect(),
            })
            .collect();
        let domain = OutDomain {
            schema_version: SCHEMA_VERSION,
            entrance: rooms[0].clone(),
            rooms,
            slots,
            houses,
        };
        let header = format!(
            "# Generated by `learner houses generate --rooms {} --slots {} --houses {} --topology {} --seed {}`.\n",
            self.rooms,
            self.slots,
            self.houses,
            format!("{:?}", self.topology).to_lowercase(),
            self.seed
        );
        let text = header + &toml::to_string(&domain).expect("a domain serializes");
        Domain::from_toml_str(&text, "the generated domain")?;
        Ok(text)
    }
}

/// Decimal digits of `n`.
fn digits(n: usize) -> usize {
    n.to_string().len()
}

/// One house's edges between room indices (room 0 the entrance).
fn edges(topology: Topology, n: usize, rng: &mut Xoshiro256PlusPlus) -> Vec<(usize, usize)> {
    // Where each room sits: the entrance first, the others shuffled.
    let mut at: Vec<usize> = (0..n).collect();
    at[1..].shuffle(rng);
    match topology {
        Topology::Line => (1..n).map(|i| (at[i - 1], at[i])).collect(),
        Topology::Star => (1..n).map(|i| (0, i)).collect(),
        Topology::Grid => {
            let cols = (1..=n).find(|c| c * c >= n).unwrap_or(n);
            let mut out = Vec::new();
            for i in 0..n {
                if (i + 1) % cols != 0 && i + 1 < n {
                    out.push((at[i], at[i + 1]));
                }
                if i + cols < n {
                    out.push((at[i], at[i + cols]));
                }
            }
            out
        }
        Topology::Random => {
            let mut out: Vec<(usize, usize)> = (1..n)
                .map(|i| (at[rng.random_range(0..i)], at[i]))
                .collect();
            for a in 0..n {
                for b in a + 1..n {
                    let joined = out
                        .iter()
                        .any(|&(x, y)| (x, y) == (a, b) || (y, x) == (a, b));
                    if !joined && rng.random_range(0..n) == 0 {
                        out.push((a, b));
                    }
                }
            }
            out
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::ids::{HouseId, RoomId};

    fn spec(rooms: usize, topology: Topology, seed: u64) -> GenerateSpec {
        GenerateSpec {
            rooms,
            slots: 4,
            houses: 10,
            topology,
            seed,
        }
    }

    const ALL: [Topology; 4] = [
        Topology::Line,
        Topology::Star,
        Topology::Grid,
        Topology::Random,
    ];

    /// Every topology and size the limits allow loads (the loader checks
    /// every §1 rule: connected, every value listed, names unique), with
    /// A = E + 2N + 2 following from it.
    #[test]
    fn every_topology_and_size_loads() {
        for topology in ALL {
            for rooms in [2, 3, 6, 9, 16] {
                let text = spec(rooms, topology, 7).generate().unwrap();
                let d = Domain::from_toml_str(&text, "generated").unwrap();
                assert_eq!(d.num_rooms(), rooms);
                assert_eq!(d.num_entities(), rooms * 4);
            }
        }
        let big = GenerateSpec {
            rooms: 32,
            slots: 2,
            ..spec(32, Topology::Random, 1)
        };
        assert_eq!(
            Domain::from_toml_str(&big.generate().unwrap(), "big")
                .unwrap()
                .num_entities(),
            64
        );
    }

    #[test]
    fn the_same_seed_gives_the_same_file_and_another_seed_another() {
        for topology in ALL {
            let a = spec(6, topology, 3).generate().unwrap();
            assert_eq!(a, spec(6, topology, 3).generate().unwrap());
            assert_ne!(a, spec(6, topology, 4).generate().unwrap());
        }
    }

    /// Hand-checked shapes: a line of N rooms has N − 1 edges and a longest
    /// shortest path of N − 1 hops; a star N − 1 edges, every room one hop
    /// from the entrance; a 3 × 3 grid 12 edges.
    #[test]
    fn topologies_have_their_shapes() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(0);
        assert_eq!(edges(Topology::Line, 6, &mut rng).len(), 5);
        assert_eq!(
            edges(Topology::Star, 6, &mut rng),
            [(0, 1), (0, 2), (0, 3), (0, 4), (0, 5)]
        );
        assert_eq!(edges(Topology::Grid, 9, &mut rng).len(), 12);
        let line = spec(6, Topology::Line, 1).generate().unwrap();
        let line = Domain::from_toml_str(&line, "line").unwrap();
        let house = line.house(HouseId::from_index(0));
        let hops = (0..6)
            .flat_map(|a| (0..6).map(move |b| (a, b)))
            .map(|(a, b)| house.distance(RoomId::from_index(a), RoomId::from_index(b)))
            .max();
        assert_eq!(hops, Some(5), "a corridor of 6 rooms is 5 hops end to end");
    }

    #[test]
    fn counts_past_the_limits_are_refused_naming_the_field() {
        let cases = [
            (spec(1, Topology::Line, 0), "rooms"),
            (spec(33, Topology::Line, 0), "rooms"),
            (
                GenerateSpec {
                    slots: 0,
                    ..spec(3, Topology::Line, 0)
                },
                "slots",
            ),
            (
                GenerateSpec {
                    slots: 5,
                    ..spec(16, Topology::Line, 0)
                },
                "slots",
            ),
            (
                GenerateSpec {
                    houses: 0,
                    ..spec(3, Topology::Line, 0)
                },
                "houses",
            ),
        ];
        for (s, field) in cases {
            let e = s.generate().unwrap_err().to_string();
            assert!(e.starts_with(field), "{s:?}: {e}");
        }
    }
}
