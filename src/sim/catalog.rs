//! What rooms are made of: room types, receptacles with their support surfaces, and pickupable
//! object categories with typical sizes and colours (several objects may share category and
//! colour: that ambiguity is the point of the benchmark).

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoomType {
    Kitchen,
    LivingRoom,
    Bedroom,
    Bathroom,
}

impl RoomType {
    pub const ALL: [RoomType; 4] = [
        RoomType::Kitchen,
        RoomType::LivingRoom,
        RoomType::Bedroom,
        RoomType::Bathroom,
    ];

    /// Floor size range (metres, both sides).
    pub fn floor(self) -> (f64, f64) {
        match self {
            RoomType::Kitchen => (3.5, 6.0),
            RoomType::LivingRoom => (4.0, 7.0),
            RoomType::Bedroom => (3.5, 6.0),
            RoomType::Bathroom => (2.5, 4.0),
        }
    }

    /// Receptacle kinds this room type holds, with how many of each (min, max).
    pub fn receptacles(self) -> &'static [(ReceptacleKind, usize, usize)] {
        use ReceptacleKind::*;
        match self {
            RoomType::Kitchen => &[
                (Counter, 2, 3),
                (Fridge, 1, 1),
                (Table, 1, 1),
                (Shelf, 0, 1),
                (Cabinet, 1, 2),
            ],
            RoomType::LivingRoom => &[
                (Sofa, 1, 2),
                (Table, 1, 2),
                (Shelf, 1, 2),
                (Cabinet, 1, 2),
                (Desk, 0, 1),
            ],
            RoomType::Bedroom => &[
                (Bed, 1, 1),
                (Dresser, 1, 1),
                (Desk, 0, 1),
                (Table, 0, 1),
                (Shelf, 1, 1),
                (Cabinet, 0, 1),
            ],
            RoomType::Bathroom => &[(Counter, 1, 1), (Shelf, 1, 1), (Cabinet, 1, 1)],
        }
    }

    /// Categories of pickupables found here: (upright and bulky ones, flat ones). RoomR's
    /// flat and small objects (smallest side under 3 cm) are about 40% of what it moves.
    pub fn categories(self) -> (&'static [&'static str], &'static [&'static str]) {
        match self {
            RoomType::Kitchen => (
                &[
                    "apple", "mug", "bowl", "bottle", "pot", "cup", "bread", "kettle",
                ],
                &[
                    "plate",
                    "spatula",
                    "knife",
                    "butter_knife",
                    "fork",
                    "spoon",
                    "credit_card",
                    "cellphone",
                ],
            ),
            RoomType::LivingRoom => (
                &["book", "vase", "pillow", "candle", "box", "statue", "mug"],
                &[
                    "remote",
                    "laptop",
                    "newspaper",
                    "credit_card",
                    "key_chain",
                    "cd",
                    "pen",
                    "cellphone",
                ],
            ),
            RoomType::Bedroom => (
                &[
                    "book",
                    "pillow",
                    "alarm_clock",
                    "teddy_bear",
                    "box",
                    "candle",
                ],
                &[
                    "laptop",
                    "cellphone",
                    "cd",
                    "pencil",
                    "pen",
                    "watch",
                    "key_chain",
                    "credit_card",
                ],
            ),
            RoomType::Bathroom => (
                &[
                    "soap_bar",
                    "towel",
                    "toilet_paper",
                    "spray_bottle",
                    "candle",
                    "cup",
                    "soap_bottle",
                ],
                &["cellphone", "watch", "key_chain", "credit_card"],
            ),
        }
    }
}

/// Smallest side (metres) below which an object counts as flat (RoomR's hard cases).
pub const FLAT: f64 = 0.03;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReceptacleKind {
    Table,
    Counter,
    Shelf,
    Bed,
    Sofa,
    /// Doors in front of a hollow inside (objects may rest behind them).
    Cabinet,
    /// Rows of drawers.
    Dresser,
    /// A table top on legs and a pedestal of drawers.
    Desk,
    /// A tall hollow box with shelves behind one door.
    Fridge,
}

impl ReceptacleKind {
    /// (width range, height, depth range) in metres, and the heights of extra shelf levels
    /// below the top as fractions of the height.
    pub fn dims(self) -> ((f64, f64), f64, (f64, f64), &'static [f64]) {
        match self {
            ReceptacleKind::Table => ((0.8, 1.6), 0.75, (0.6, 0.9), &[]),
            ReceptacleKind::Counter => ((1.0, 2.0), 0.9, (0.55, 0.65), &[]),
            ReceptacleKind::Shelf => ((0.6, 1.2), 1.6, (0.3, 0.4), &[0.25, 0.5, 0.75]),
            ReceptacleKind::Bed => ((1.4, 1.8), 0.55, (1.9, 2.1), &[]),
            ReceptacleKind::Sofa => ((1.6, 2.2), 0.45, (0.8, 0.9), &[]),
            ReceptacleKind::Cabinet => ((0.5, 1.0), 0.8, (0.4, 0.5), &[]),
            ReceptacleKind::Dresser => ((0.8, 1.4), 0.85, (0.45, 0.55), &[]),
            ReceptacleKind::Desk => ((1.0, 1.5), 0.75, (0.55, 0.7), &[]),
            ReceptacleKind::Fridge => ((0.65, 0.8), 1.8, (0.65, 0.75), &[1.0 / 3.0, 2.0 / 3.0]),
        }
    }

    /// Whether this kind stands against a wall (else anywhere on the floor).
    pub fn against_wall(self) -> bool {
        !matches!(self, ReceptacleKind::Table)
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    /// An oriented box.
    Box,
    /// An upright cylinder; its size is (diameter, height, diameter).
    Cylinder,
}

/// A pickupable category: typical size (x, y, z) in metres, shape, and its colour palette (rgb
/// 0..1).
pub struct Category {
    pub name: &'static str,
    pub size: [f64; 3],
    pub shape: Shape,
    pub colours: &'static [[f32; 3]],
}

const RED: [f32; 3] = [0.8, 0.15, 0.12];
const GREEN: [f32; 3] = [0.2, 0.65, 0.25];
const BLUE: [f32; 3] = [0.15, 0.3, 0.8];
const WHITE: [f32; 3] = [0.92, 0.92, 0.9];
const BLACK: [f32; 3] = [0.08, 0.08, 0.1];
const YELLOW: [f32; 3] = [0.9, 0.8, 0.15];
const BROWN: [f32; 3] = [0.5, 0.32, 0.15];
const GREY: [f32; 3] = [0.55, 0.55, 0.58];
const PINK: [f32; 3] = [0.9, 0.5, 0.65];

pub static CATEGORIES: &[Category] = &[
    Category {
        name: "apple",
        size: [0.08, 0.08, 0.08],
        shape: Shape::Cylinder,
        colours: &[RED, GREEN],
    },
    Category {
        name: "mug",
        size: [0.09, 0.1, 0.09],
        shape: Shape::Cylinder,
        colours: &[WHITE, BLUE, RED],
    },
    Category {
        name: "bowl",
        size: [0.16, 0.07, 0.16],
        shape: Shape::Cylinder,
        colours: &[WHITE, BLUE],
    },
    Category {
        name: "plate",
        size: [0.24, 0.02, 0.24],
        shape: Shape::Cylinder,
        colours: &[WHITE],
    },
    Category {
        name: "bottle",
        size: [0.07, 0.28, 0.07],
        shape: Shape::Cylinder,
        colours: &[GREEN, BROWN],
    },
    Category {
        name: "pot",
        size: [0.24, 0.14, 0.24],
        shape: Shape::Cylinder,
        colours: &[GREY, BLACK],
    },
    Category {
        name: "cup",
        size: [0.07, 0.09, 0.07],
        shape: Shape::Cylinder,
        colours: &[WHITE, YELLOW],
    },
    Category {
        name: "bread",
        size: [0.25, 0.1, 0.12],
        shape: Shape::Box,
        colours: &[BROWN],
    },
    Category {
        name: "spatula",
        size: [0.08, 0.02, 0.3],
        shape: Shape::Box,
        colours: &[BLACK],
    },
    Category {
        name: "kettle",
        size: [0.2, 0.22, 0.16],
        shape: Shape::Box,
        colours: &[GREY, RED],
    },
    Category {
        name: "book",
        size: [0.16, 0.04, 0.23],
        shape: Shape::Box,
        colours: &[RED, BLUE, GREEN],
    },
    Category {
        name: "remote",
        size: [0.05, 0.02, 0.17],
        shape: Shape::Box,
        colours: &[BLACK],
    },
    Category {
        name: "vase",
        size: [0.12, 0.3, 0.12],
        shape: Shape::Cylinder,
        colours: &[BLUE, WHITE],
    },
    Category {
        name: "laptop",
        size: [0.33, 0.02, 0.23],
        shape: Shape::Box,
        colours: &[GREY, BLACK],
    },
    Category {
        name: "pillow",
        size: [0.45, 0.14, 0.45],
        shape: Shape::Box,
        colours: &[WHITE, YELLOW, BLUE],
    },
    Category {
        name: "candle",
        size: [0.07, 0.12, 0.07],
        shape: Shape::Cylinder,
        colours: &[WHITE, RED],
    },
    Category {
        name: "box",
        size: [0.3, 0.2, 0.25],
        shape: Shape::Box,
        colours: &[BROWN],
    },
    Category {
        name: "statue",
        size: [0.1, 0.25, 0.1],
        shape: Shape::Box,
        colours: &[GREY, BLACK],
    },
    Category {
        name: "alarm_clock",
        size: [0.14, 0.1, 0.07],
        shape: Shape::Box,
        colours: &[BLACK, RED],
    },
    Category {
        name: "cellphone",
        size: [0.07, 0.01, 0.15],
        shape: Shape::Box,
        colours: &[BLACK],
    },
    Category {
        name: "teddy_bear",
        size: [0.25, 0.3, 0.2],
        shape: Shape::Box,
        colours: &[BROWN, PINK],
    },
    Category {
        name: "soap_bar",
        size: [0.09, 0.035, 0.06],
        shape: Shape::Box,
        colours: &[WHITE, PINK],
    },
    Category {
        name: "towel",
        size: [0.35, 0.05, 0.25],
        shape: Shape::Box,
        colours: &[WHITE, BLUE],
    },
    Category {
        name: "toilet_paper",
        size: [0.11, 0.11, 0.11],
        shape: Shape::Cylinder,
        colours: &[WHITE],
    },
    Category {
        name: "spray_bottle",
        size: [0.08, 0.25, 0.08],
        shape: Shape::Cylinder,
        colours: &[BLUE, GREEN],
    },
    Category {
        name: "soap_bottle",
        size: [0.07, 0.18, 0.07],
        shape: Shape::Cylinder,
        colours: &[PINK, WHITE],
    },
    Category {
        name: "credit_card",
        size: [0.085, 0.001, 0.054],
        shape: Shape::Box,
        colours: &[BLUE, RED, GREY, WHITE],
    },
    Category {
        name: "pen",
        size: [0.012, 0.012, 0.14],
        shape: Shape::Box,
        colours: &[BLUE, BLACK, RED],
    },
    Category {
        name: "pencil",
        size: [0.008, 0.008, 0.18],
        shape: Shape::Box,
        colours: &[YELLOW, GREEN],
    },
    Category {
        name: "cd",
        size: [0.12, 0.0012, 0.12],
        shape: Shape::Cylinder,
        colours: &[GREY, WHITE],
    },
    Category {
        name: "key_chain",
        size: [0.06, 0.015, 0.04],
        shape: Shape::Box,
        colours: &[GREY, YELLOW],
    },
    Category {
        name: "watch",
        size: [0.045, 0.012, 0.22],
        shape: Shape::Box,
        colours: &[BLACK, BROWN, GREY],
    },
    Category {
        name: "newspaper",
        size: [0.3, 0.01, 0.42],
        shape: Shape::Box,
        colours: &[GREY, WHITE],
    },
    Category {
        name: "knife",
        size: [0.025, 0.02, 0.3],
        shape: Shape::Box,
        colours: &[GREY, BLACK],
    },
    Category {
        name: "butter_knife",
        size: [0.02, 0.008, 0.2],
        shape: Shape::Box,
        colours: &[GREY],
    },
    Category {
        name: "fork",
        size: [0.025, 0.012, 0.19],
        shape: Shape::Box,
        colours: &[GREY],
    },
    Category {
        name: "spoon",
        size: [0.04, 0.014, 0.18],
        shape: Shape::Box,
        colours: &[GREY, WHITE],
    },
];

pub fn category(name: &str) -> &'static Category {
    CATEGORIES
        .iter()
        .find(|c| c.name == name)
        .unwrap_or_else(|| panic!("unknown category {name}"))
}
