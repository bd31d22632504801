//! What a DRR node says about a resource it wrote ([`drr_engine::Vocabulary::Meta`]): one
//! enum, so a node reads back the variant it expects with an accessor (`Meta::image`) and the
//! compiler knows every kind there is. Nodes write any variant's type directly
//! (`ctx.set_meta(tile, bytes, rect)`) through its `From`.

use super::guard::TileWitnesses;
use super::occupancy::{Occupancy, Solid};
use super::similarity::SimilarityMeta;
use super::stored::HostStored;
use super::{ImageMeta, TileRect};

/// Declares the enum, an accessor per variant and a `From` per variant's type.
macro_rules! meta {
    ($($(#[$doc:meta])* $variant:ident($ty:ty) => $get:ident),* $(,)?) => {
        #[derive(Clone, Debug, PartialEq)]
        pub enum Meta {
            $($(#[$doc])* $variant($ty),)*
        }

        impl Meta {
            $(
                pub fn $get(&self) -> Option<&$ty> {
                    match self {
                        Meta::$variant(v) => Some(v),
                        #[allow(unreachable_patterns)]
                        _ => None,
                    }
                }
            )*
        }

        $(
            impl From<$ty> for Meta {
                fn from(v: $ty) -> Meta {
                    Meta::$variant(v)
                }
            }
        )*
    };
}

meta! {
    /// A whole image's shape and what its values are (the frame's output, say).
    Image(ImageMeta) => image,
    /// The part of the detector a tile covers.
    Tile(TileRect) => tile_rect,
    /// What setup learnt about a brick's occupancy grid.
    Occupancy(Occupancy) => occupancy,
    /// The blocks of a brick every ray that crosses them must see.
    Solid(Solid) => solid,
    /// The witness pixels a frame recorded for a tile, checked after the frame.
    Witnesses(TileWitnesses) => witnesses,
    /// Where a similarity frame's results are.
    Similarity(SimilarityMeta) => similarity,
    /// A brick stored on the host, and its grids (see stored.rs).
    HostStored(HostStored) => host_stored,
}
