//! Newtypes for the indices the domain hands out: rooms, entities, houses.
//!
//! Each is a small index into the domain's ordered lists; none is ever built
//! from a name except by the domain loader.

macro_rules! index_newtype {
    ($(#[$doc:meta])* $name:ident, $repr:ty) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize)]
        #[serde(transparent)]
        pub struct $name(pub $repr);

        impl $name {
            /// The id of the element at `index`.
            #[inline]
            pub fn from_index(index: usize) -> Self {
                Self(<$repr>::try_from(index).expect(concat!(stringify!($name), " index out of range")))
            }

            /// The index this id stands for.
            #[inline]
            pub fn index(self) -> usize {
                usize::from(self.0)
            }
        }
    };
}

index_newtype!(
    /// A room: an index into `Domain::rooms`.
    RoomId,
    u8
);
index_newtype!(
    /// An entity, a (room, slot) pair: an index into `Domain::entities`.
    EntityId,
    u8
);
index_newtype!(
    /// A house: an index into `Domain::houses`.
    HouseId,
    u16
);
