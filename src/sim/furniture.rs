//! Receptacles as solids: cases, counters, tables and shelves built from boards, with their
//! surfaces, drawers and doors (the openables), in a receptacle's local frame.

use super::catalog::ReceptacleKind;
use super::room::{Openable, Surface};
use crate::scene::geometry::OrientedBox;
use crate::scene::openable::{Motion, Openable as Part};

/// What a receptacle is made of: solid parts, surfaces, openables (their indices in the room
/// start at `first_openable`), and how far its openables reach forward.
pub(super) struct Built {
    pub parts: Vec<OrientedBox>,
    pub surfaces: Vec<Surface>,
    pub openables: Vec<Openable>,
    pub reach: f64,
}

/// Board thickness of cases, the gap around a drawer or door, a tray's wall thickness, and a
/// drawer front's or door's thickness (metres).
const BOARD: f64 = 0.02;
const GAP: f64 = 0.004;
const TRAY: f64 = 0.01;
const FRONT: f64 = 0.02;

/// What fills one compartment of a case's front.
#[derive(Clone, Copy, PartialEq)]
enum Front {
    Drawer,
    /// A door, with interior shelves at these fractions of the compartment's height.
    Door(&'static [f64]),
}

/// A row of `columns` equal compartments between heights `y0` and `y1`.
struct Row {
    y0: f64,
    y1: f64,
    front: Front,
    columns: usize,
}

/// Builds receptacle parts in the local frame of bounds `b` (x across, y up from the floor,
/// z forward; the back at -depth/2).
struct Workshop<'a> {
    b: &'a OrientedBox,
    receptacle: usize,
    first_openable: usize,
    colour: [f32; 3],
    out: Built,
}

impl Workshop<'_> {
    /// A box spanning local [x0, x1] x [y0, y1] x [z0, z1].
    fn span(&self, x: [f64; 2], y: [f64; 2], z: [f64; 2]) -> OrientedBox {
        let r = self
            .b
            .rotate([0.5 * (x[0] + x[1]), 0.0, 0.5 * (z[0] + z[1])]);
        OrientedBox {
            center: [
                self.b.center[0] + r[0],
                0.5 * (y[0] + y[1]),
                self.b.center[2] + r[2],
            ],
            yaw: self.b.yaw,
            size: [x[1] - x[0], y[1] - y[0], z[1] - z[0]],
        }
    }

    fn solid(&mut self, x: [f64; 2], y: [f64; 2], z: [f64; 2]) {
        let part = self.span(x, y, z);
        self.out.parts.push(part);
    }

    /// A surface on top of local rectangle x, z at height y.
    fn surface(
        &mut self,
        x: [f64; 2],
        y: f64,
        z: [f64; 2],
        clearance: f64,
        openable: Option<usize>,
    ) {
        self.out.surfaces.push(Surface {
            receptacle: self.receptacle,
            rect: self.span(x, [y, y], z),
            clearance,
            openable,
        });
    }

    fn next_openable(&self) -> usize {
        self.first_openable + self.out.openables.len()
    }

    /// A case over local x in `x`, z in `z`, from height `base` up to the last row's top (the
    /// caller puts a board or top above it): side panels, back, a plinth below the first row,
    /// a floor board per row, column dividers, and each compartment's front.
    fn case(&mut self, x: [f64; 2], z: [f64; 2], base: f64, rows: &[Row], category: &str) {
        let top = rows.last().map_or(base, |r| r.y1);
        let first = rows.first().map_or(base, |r| r.y0);
        let inner = [x[0] + BOARD, x[1] - BOARD];
        self.solid([x[0], inner[0]], [base, top], z);
        self.solid([inner[1], x[1]], [base, top], z);
        self.solid(inner, [first, top], [z[0], z[0] + BOARD]);
        let body_z = [z[0] + BOARD, z[1]];
        self.solid(inner, [base, first + BOARD], body_z);
        for (i, row) in rows.iter().enumerate() {
            if i > 0 {
                self.solid(inner, [row.y0, row.y0 + BOARD], body_z);
            }
            let cy = [row.y0 + BOARD, row.y1];
            let pitch = (inner[1] - inner[0] + BOARD) / row.columns as f64;
            for c in 0..row.columns {
                let cx = [
                    inner[0] + c as f64 * pitch,
                    inner[0] + (c + 1) as f64 * pitch - BOARD,
                ];
                if c + 1 < row.columns {
                    self.solid([cx[1], cx[1] + BOARD], cy, body_z);
                }
                // Doors of a row open away from each other: the left half hinged left.
                let hinge_left = 2 * c < row.columns;
                self.compartment(cx, cy, body_z, row.front, hinge_left, category);
            }
        }
    }

    fn compartment(
        &mut self,
        cx: [f64; 2],
        cy: [f64; 2],
        cz: [f64; 2],
        front: Front,
        hinge_left: bool,
        category: &str,
    ) {
        let j = self.next_openable();
        let colour = self.colour.map(|c| c * 0.9);
        let (ox, oy) = ([cx[0] + GAP, cx[1] - GAP], [cy[0] + GAP, cy[1] - GAP]);
        match front {
            Front::Drawer => {
                let oz = [cz[0] + GAP, cz[1]];
                let wall = [oy[0] + TRAY, oy[0] + TRAY + 0.6 * (oy[1] - oy[0] - TRAY)];
                let inside_z = [oz[0], oz[1] - FRONT];
                let parts = vec![
                    self.span(ox, oy, [oz[1] - FRONT, oz[1]]),
                    self.span(ox, [oy[0], oy[0] + TRAY], inside_z),
                    self.span([ox[0], ox[0] + TRAY], wall, inside_z),
                    self.span([ox[1] - TRAY, ox[1]], wall, inside_z),
                    self.span([ox[0] + TRAY, ox[1] - TRAY], wall, [oz[0], oz[0] + TRAY]),
                ];
                let travel = 0.75 * (oz[1] - oz[0]);
                let bottom = oy[0] + TRAY;
                self.surface(
                    [ox[0] + TRAY + 0.005, ox[1] - TRAY - 0.005],
                    bottom,
                    [oz[0] + TRAY + 0.005, oz[1] - FRONT - 0.005],
                    cy[1] - bottom - 0.01,
                    Some(j),
                );
                self.out.reach = self.out.reach.max(travel);
                let outline = self.span(ox, oy, oz);
                self.out.openables.push(Openable {
                    receptacle: self.receptacle,
                    part: Part {
                        category: "drawer".into(),
                        motion: Motion::Slide {
                            direction: self.b.rotate([0.0, 0.0, 1.0]),
                            travel,
                        },
                        parts,
                        outline,
                    },
                    colour,
                    openness: 0.0,
                });
            }
            Front::Door(shelves) => {
                let panel = self.span(ox, oy, [cz[1] - FRONT, cz[1]]);
                let inside_z = [cz[0], cz[1] - FRONT - GAP];
                let mut levels = vec![cy[0]];
                for f in shelves {
                    let y = cy[0] + f * (cy[1] - cy[0]);
                    self.solid(cx, [y, y + BOARD], inside_z);
                    levels.push(y + BOARD);
                }
                for (k, &y) in levels.iter().enumerate() {
                    let ceiling = levels.get(k + 1).map_or(cy[1], |next| next - BOARD);
                    self.surface(
                        [cx[0] + 0.01, cx[1] - 0.01],
                        y,
                        [inside_z[0] + 0.01, inside_z[1] - 0.01],
                        ceiling - y - 0.01,
                        Some(j),
                    );
                }
                let (hx, swing) = if hinge_left {
                    (ox[0], -90.0)
                } else {
                    (ox[1], 90.0)
                };
                let r = self.b.rotate([hx, 0.0, cz[1]]);
                self.out.reach = self.out.reach.max(ox[1] - ox[0] + FRONT);
                self.out.openables.push(Openable {
                    receptacle: self.receptacle,
                    part: Part {
                        category: category.into(),
                        motion: Motion::Swing {
                            hinge: [self.b.center[0] + r[0], 0.0, self.b.center[2] + r[2]],
                            swing,
                        },
                        parts: vec![panel],
                        outline: panel,
                    },
                    colour,
                    openness: 0.0,
                });
            }
        }
    }
}

/// Microwave size on a counter: width, height, depth.
const MICROWAVE: [f64; 3] = [0.5, 0.3, 0.38];

/// The parts, surfaces and openables of a receptacle of `kind` with bounds `b`; `microwave`
/// puts one on a counter's right end.
pub(super) fn build(
    kind: ReceptacleKind,
    b: &OrientedBox,
    index: usize,
    first_openable: usize,
    colour: [f32; 3],
    microwave: bool,
) -> Built {
    let (w, h, d) = (b.size[0], b.size[1], b.size[2]);
    let mut f = Workshop {
        b,
        receptacle: index,
        first_openable,
        colour,
        out: Built {
            parts: Vec::new(),
            surfaces: Vec::new(),
            openables: Vec::new(),
            reach: 0.0,
        },
    };
    let (xs, zs) = ([-w / 2.0, w / 2.0], [-d / 2.0, d / 2.0]);
    let board = 0.03;
    // A top board over the whole piece with a surface on it (inset 2 cm).
    let top = |f: &mut Workshop, x_hi: f64| {
        f.solid(xs, [h - board, h], zs);
        f.surface(
            [xs[0] + 0.02, x_hi - 0.02],
            h,
            [zs[0] + 0.02, zs[1] - 0.02],
            0.6,
            None,
        );
    };
    let columns = |width: f64, pitch: f64| ((width / pitch).round() as usize).max(1);
    match kind {
        ReceptacleKind::Table => {
            f.solid(xs, [h - board, h], zs);
            for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                let (x, z) = (sx * (w / 2.0 - 0.05), sz * (d / 2.0 - 0.05));
                f.solid(
                    [x - 0.025, x + 0.025],
                    [0.0, h - board],
                    [z - 0.025, z + 0.025],
                );
            }
            f.surface(
                [xs[0] + 0.02, xs[1] - 0.02],
                h,
                [zs[0] + 0.02, zs[1] - 0.02],
                0.6,
                None,
            );
        }
        ReceptacleKind::Shelf => {
            let (_, _, _, levels) = kind.dims();
            let mut heights: Vec<f64> = levels.iter().map(|l| l * h).collect();
            heights.push(h);
            f.solid([xs[0], xs[0] + board], [0.0, h], zs);
            f.solid([xs[1] - board, xs[1]], [0.0, h], zs);
            f.solid(xs, [0.0, h], [zs[0], zs[0] + board]);
            for (i, &y) in heights.iter().enumerate() {
                f.solid(xs, [y - board, y], zs);
                let clearance = heights
                    .get(i + 1)
                    .map_or(0.5, |next| next - y - board - 0.01);
                // Inside the frame: clear of the side panels and the back.
                let inset = board + 0.01;
                f.surface(
                    [xs[0] + inset, xs[1] - inset],
                    y,
                    [zs[0] + inset + board, zs[1] - inset],
                    clearance,
                    None,
                );
            }
        }
        ReceptacleKind::Counter => {
            let n = columns(w, 0.5);
            let rows = [
                Row {
                    y0: 0.1,
                    y1: 0.68,
                    front: Front::Door(&[]),
                    columns: n,
                },
                Row {
                    y0: 0.68,
                    y1: h - board,
                    front: Front::Drawer,
                    columns: n,
                },
            ];
            f.case(xs, zs, 0.0, &rows, "cabinet");
            if microwave {
                let [mw, mh, md] = MICROWAVE;
                let mx = [xs[1] - 0.02 - mw, xs[1] - 0.02];
                let mz = [zs[1] - md, zs[1]];
                let row = [Row {
                    y0: h,
                    y1: h + mh - BOARD,
                    front: Front::Door(&[]),
                    columns: 1,
                }];
                f.case(mx, mz, h, &row, "microwave");
                f.solid(mx, [h + mh - BOARD, h + mh], mz);
                top(&mut f, mx[0] - 0.05);
            } else {
                top(&mut f, xs[1]);
            }
        }
        ReceptacleKind::Cabinet => {
            let rows = [Row {
                y0: 0.05,
                y1: h - board,
                front: Front::Door(&[0.5]),
                columns: if w > 0.7 { 2 } else { 1 },
            }];
            f.case(xs, zs, 0.0, &rows, "cabinet");
            top(&mut f, xs[1]);
        }
        ReceptacleKind::Dresser => {
            let n = if w >= 1.0 { 2 } else { 1 };
            let ys = [0.06, 0.31, 0.56, h - board];
            let rows: Vec<Row> = (0..3)
                .map(|i| Row {
                    y0: ys[i],
                    y1: ys[i + 1],
                    front: Front::Drawer,
                    columns: n,
                })
                .collect();
            f.case(xs, zs, 0.0, &rows, "drawer");
            top(&mut f, xs[1]);
        }
        ReceptacleKind::Desk => {
            let ys = [0.05, 0.38, h - board];
            let rows: Vec<Row> = (0..2)
                .map(|i| Row {
                    y0: ys[i],
                    y1: ys[i + 1],
                    front: Front::Drawer,
                    columns: 1,
                })
                .collect();
            f.case([xs[1] - 0.42, xs[1]], zs, 0.0, &rows, "drawer");
            for sz in [-1.0, 1.0] {
                let (x, z) = (xs[0] + 0.05, sz * (d / 2.0 - 0.05));
                f.solid(
                    [x - 0.025, x + 0.025],
                    [0.0, h - board],
                    [z - 0.025, z + 0.025],
                );
            }
            top(&mut f, xs[1]);
        }
        ReceptacleKind::Fridge => {
            let (_, _, _, shelves) = kind.dims();
            let rows = [Row {
                y0: 0.05,
                y1: h - board,
                front: Front::Door(shelves),
                columns: 1,
            }];
            f.case(xs, zs, 0.0, &rows, "fridge");
            // Its top is out of the camera's view: no surface there.
            f.solid(xs, [h - board, h], zs);
        }
        // Solid blocks with a usable top.
        ReceptacleKind::Bed | ReceptacleKind::Sofa => {
            f.solid(xs, [0.0, h], zs);
            f.surface(
                [xs[0] + 0.02, xs[1] - 0.02],
                h,
                [zs[0] + 0.02, zs[1] - 0.02],
                0.6,
                None,
            );
        }
    }
    f.out
}
