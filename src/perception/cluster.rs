//! Connected components over the changed voxels (SPEC section 4): 26-connectivity, components
//! under a minimum point count dropped as noise, the rest ordered by their smallest voxel
//! index, so the order never depends on thread scheduling.

use super::caps::MAX_CLUSTERS;
use super::difference::Grid;

/// Components of one side's changed points.
#[derive(Clone, Debug, PartialEq)]
pub struct Components {
    /// Per point: its component, or `None` for noise.
    pub label: Vec<Option<u32>>,
    /// Points per component.
    pub sizes: Vec<usize>,
    /// Points in components dropped as noise.
    pub noise_points: usize,
    /// Components dropped as noise.
    pub noise_components: usize,
}

impl Components {
    pub fn count(&self) -> usize {
        self.sizes.len()
    }

    /// These components without those whose points `frame_of` puts in fewer than `min_views`
    /// frames (they join the noise; the others keep their order, numbered anew).
    pub fn seen_in(self, frame_of: impl Fn(usize) -> usize, min_views: usize) -> Components {
        let mut views: Vec<std::collections::BTreeSet<usize>> =
            vec![Default::default(); self.count()];
        for (i, l) in self.label.iter().enumerate() {
            if let Some(l) = l {
                if views[*l as usize].len() < min_views {
                    views[*l as usize].insert(frame_of(i));
                }
            }
        }
        let mut renumber = vec![None; self.count()];
        let mut out = Components {
            label: Vec::new(),
            sizes: Vec::new(),
            ..self
        };
        for (l, v) in views.iter().enumerate() {
            if v.len() >= min_views {
                renumber[l] = Some(out.sizes.len() as u32);
                out.sizes.push(self.sizes[l]);
            } else {
                out.noise_points += self.sizes[l];
                out.noise_components += 1;
            }
        }
        out.label = self
            .label
            .iter()
            .map(|l| l.and_then(|l| renumber[l as usize]))
            .collect();
        out
    }
}

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        parent[i as usize] = parent[parent[i as usize] as usize];
        i = parent[i as usize];
    }
    i
}

/// Labels the changed points `xyz` (on `grid`) by 26-connected component of their voxels.
pub fn components(grid: &Grid, xyz: &[[f32; 3]], min_points: usize) -> Components {
    components_by_colour(grid, xyz, None, min_points)
}

/// The chromaticity of an rgb colour: its channels over their sum, which shading (one factor
/// on all three) leaves alone; near black it tends to grey instead of blowing up.
pub fn chromaticity(c: [u8; 3]) -> [f32; 3] {
    let e = 5.0;
    let s = c.iter().map(|&v| v as f32).sum::<f32>() + 3.0 * e;
    c.map(|v| (v as f32 + e) / s)
}

/// [`components`] where neighbouring voxels join only if their mean chromaticities (of
/// `colour = (per-point rgb, tolerance)`) are within the tolerance: two touching objects of
/// different hues stay apart (SPEC section 4 allows splitting by colour), while one object's
/// faces, shaded differently, keep their hue.
pub fn components_by_colour(
    grid: &Grid,
    xyz: &[[f32; 3]],
    colour: Option<(&[[u8; 3]], f32)>,
    min_points: usize,
) -> Components {
    // The occupied voxels, sorted, with their point counts.
    let keys: Vec<u32> = xyz.iter().map(|x| grid.linear(grid.voxel_of(x))).collect();
    let mut voxels = keys.clone();
    voxels.sort_unstable();
    voxels.dedup();
    let slot = |key: u32| voxels.binary_search(&key).ok();
    // Mean chromaticity per voxel.
    let hue: Vec<[f32; 3]> = match colour {
        Some((rgb, _)) => {
            let mut sum = vec![[0.0f32; 4]; voxels.len()];
            for (k, c) in keys.iter().zip(rgb) {
                let s = &mut sum[slot(*k).expect("own voxel")];
                let h = chromaticity(*c);
                for a in 0..3 {
                    s[a] += h[a];
                }
                s[3] += 1.0;
            }
            sum.iter()
                .map(|s| [s[0] / s[3], s[1] / s[3], s[2] / s[3]])
                .collect()
        }
        None => Vec::new(),
    };
    let apart = |i: usize, j: usize| match colour {
        Some((_, tol)) => {
            let d = (0..3)
                .map(|a| (hue[i][a] - hue[j][a]).powi(2))
                .sum::<f32>()
                .sqrt();
            d > tol
        }
        None => false,
    };
    let mut parent: Vec<u32> = (0..voxels.len() as u32).collect();
    let [nx, ny, nz] = grid.dims.map(|d| d as i64);
    for (i, &key) in voxels.iter().enumerate() {
        let key = key as i64;
        let (x, y, z) = (key / (ny * nz), key / nz % ny, key % nz);
        for dx in -1..=1i64 {
            for dy in -1..=1i64 {
                for dz in -1..=1i64 {
                    let (a, b, c) = (x + dx, y + dy, z + dz);
                    if (dx, dy, dz) == (0, 0, 0)
                        || !(0..nx).contains(&a)
                        || !(0..ny).contains(&b)
                        || !(0..nz).contains(&c)
                    {
                        continue;
                    }
                    if let Some(j) = slot(((a * ny + b) * nz + c) as u32).filter(|&j| !apart(i, j))
                    {
                        let (ri, rj) = (find(&mut parent, i as u32), find(&mut parent, j as u32));
                        // The smaller index is the root: a root is its set's smallest voxel.
                        if ri != rj {
                            parent[ri.max(rj) as usize] = ri.min(rj);
                        }
                    }
                }
            }
        }
    }
    let roots: Vec<u32> = (0..voxels.len() as u32)
        .map(|i| find(&mut parent, i))
        .collect();
    let mut counts = vec![0usize; voxels.len()];
    let point_root: Vec<u32> = keys
        .iter()
        .map(|&k| roots[slot(k).expect("own voxel")])
        .collect();
    for &r in &point_root {
        counts[r as usize] += 1;
    }
    // Roots in ascending voxel order are the components in the order of their smallest voxel.
    let mut id = vec![None; voxels.len()];
    let (mut sizes, mut noise_points, mut noise_components) = (Vec::new(), 0, 0);
    for r in 0..voxels.len() {
        if roots[r] as usize != r {
            continue;
        }
        if counts[r] >= min_points {
            id[r] = Some(sizes.len() as u32);
            sizes.push(counts[r]);
        } else {
            noise_points += counts[r];
            noise_components += 1;
        }
    }
    // More components than a side keeps (a misregistered pair of stages gives hundreds of
    // slivers): the largest are kept, in their order, and the rest count as noise.
    if sizes.len() > MAX_CLUSTERS {
        let mut by_size: Vec<usize> = (0..sizes.len()).collect();
        by_size.sort_by(|&a, &b| sizes[b].cmp(&sizes[a]).then(a.cmp(&b)));
        let mut keep = vec![false; sizes.len()];
        by_size[..MAX_CLUSTERS].iter().for_each(|&c| keep[c] = true);
        let mut renumber = vec![None; sizes.len()];
        let mut kept_sizes = Vec::with_capacity(MAX_CLUSTERS);
        for (c, &n) in sizes.iter().enumerate() {
            if keep[c] {
                renumber[c] = Some(kept_sizes.len() as u32);
                kept_sizes.push(n);
            } else {
                noise_points += n;
                noise_components += 1;
            }
        }
        for slot in id.iter_mut() {
            *slot = slot.and_then(|c| renumber[c as usize]);
        }
        sizes = kept_sizes;
    }
    Components {
        label: point_root.iter().map(|&r| id[r as usize]).collect(),
        sizes,
        noise_points,
        noise_components,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beyond_the_mixture_limit_the_largest_components_are_kept() {
        // 300 isolated voxels on a 2-voxel lattice, component i holding 1 + i % 7 points.
        let grid = Grid::covering(&[[[0.0; 3], [4.0; 3]]], 0.1).unwrap();
        let mut pts = Vec::new();
        for i in 0..300usize {
            let v = [(i % 20) * 2, (i / 20) * 2, 0].map(|x| x as f32 * 0.1 + 0.05);
            pts.extend(std::iter::repeat_n(v, 1 + i % 7));
        }
        let got = components(&grid, &pts, 1);
        assert_eq!(got.count(), MAX_CLUSTERS);
        let mut all: Vec<usize> = (0..300).map(|i| 1 + i % 7).collect();
        all.sort_unstable_by(|a, b| b.cmp(a));
        let mut kept = got.sizes.clone();
        kept.sort_unstable_by(|a, b| b.cmp(a));
        assert_eq!(kept, all[..MAX_CLUSTERS]);
        let dropped: usize = all[MAX_CLUSTERS..].iter().sum();
        assert_eq!(
            (got.noise_components, got.noise_points),
            (300 - MAX_CLUSTERS, dropped)
        );
        // Labels stay dense and agree with the sizes.
        for (c, &n) in got.sizes.iter().enumerate() {
            assert_eq!(
                got.label.iter().filter(|l| **l == Some(c as u32)).count(),
                n
            );
        }
    }

    #[test]
    fn components_join_diagonal_neighbours_and_drop_small_ones() {
        let grid = Grid::covering(&[[[0.0; 3], [1.0; 3]]], 0.1).unwrap();
        let c = |v: [f32; 3]| v.map(|x| x * 0.1 + 0.05);
        let mut pts = vec![c([1.0, 1.0, 1.0]), c([2.0, 2.0, 2.0]), c([2.0, 2.0, 2.0])];
        // A separate pair two voxels away, and a lone point (noise at min_points 2).
        pts.extend([c([5.0, 2.0, 2.0]), c([6.0, 3.0, 2.0]), c([9.0, 9.0, 9.0])]);
        // Listed after the others but with the smallest voxel: it must come first.
        pts.push(c([0.0, 5.0, 0.0]));
        pts.push(c([0.0, 5.0, 1.0]));
        let got = components(&grid, &pts, 2);
        assert_eq!(got.sizes, vec![2, 3, 2]);
        assert_eq!(
            got.label,
            vec![
                Some(1),
                Some(1),
                Some(1),
                Some(2),
                Some(2),
                None,
                Some(0),
                Some(0)
            ]
        );
        assert_eq!((got.noise_points, got.noise_components), (1, 1));
    }

    /// Two touching runs of voxels, one red and one blue: one component by connectivity, two
    /// when split by colour; a red run shaded darker on one side (the same hue) stays one.
    #[test]
    fn colour_splits_touching_objects_of_different_hues_only() {
        let grid = Grid::covering(&[[[0.0; 3], [1.0; 3]]], 0.1).unwrap();
        let c = |x: f32| [x * 0.1 + 0.05, 0.15, 0.15];
        let pts: Vec<[f32; 3]> = (1..7).map(|x| c(x as f32)).collect();
        let red = [200, 30, 20];
        let dark_red = [100, 15, 10];
        let blue = [20, 40, 200];
        let two: Vec<[u8; 3]> = (1..7).map(|x| if x < 4 { red } else { blue }).collect();
        assert_eq!(components(&grid, &pts, 1).count(), 1);
        let split = components_by_colour(&grid, &pts, Some((&two, 0.08)), 1);
        assert_eq!(split.sizes, vec![3, 3]);
        let shaded: Vec<[u8; 3]> = (1..7).map(|x| if x < 4 { red } else { dark_red }).collect();
        assert_eq!(
            components_by_colour(&grid, &pts, Some((&shaded, 0.08)), 1).count(),
            1
        );
    }

    /// A component whose points come from one frame joins the noise; the others keep their
    /// order, renumbered, and noise stays noise.
    #[test]
    fn components_seen_in_too_few_frames_are_noise() {
        let c = Components {
            label: vec![Some(0), Some(1), Some(0), None, Some(2), Some(1), Some(2)],
            sizes: vec![2, 2, 2],
            noise_points: 1,
            noise_components: 1,
        };
        // Point i lies in frame frame[i]: component 1 is frame 5's alone.
        let frame = [0, 5, 1, 3, 2, 5, 2];
        let got = c.clone().seen_in(|i| frame[i], 2);
        assert_eq!(got.sizes, vec![2]);
        assert_eq!(
            got.label,
            vec![Some(0), None, Some(0), None, None, None, None]
        );
        assert_eq!((got.noise_points, got.noise_components), (5, 3));
        assert_eq!(c.clone().seen_in(|i| frame[i], 1), c);
    }
}
