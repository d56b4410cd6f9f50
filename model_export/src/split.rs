//! Channel groups for the expanded MBConv tensors. Per-tensor int8 gives every channel of a tensor
//! the same grid; in an expansion, a few channels span a hundredth of the widest one's range, and the
//! depthwise convolution after them multiplies them by up to a few hundred (BatchNorm folded), so a
//! grid step of the widest channel erases them. The exporter builds such a block's expansion, SiLU
//! and depthwise convolution once per group of channels of similar range (each group its own int8
//! grid) and concatenates the depthwise outputs; the channel order this makes is absorbed into the
//! weights that follow, so the float network computes the same function ([`crate::student`]).

use std::collections::BTreeMap;

use crate::graph::{NodeId, Ranges};

/// The widest range a group may span, as a multiple of its narrowest channel's: every channel then
/// keeps at least 256 / 8 = 32 steps of its group's grid (but in the groups that alignment widens
/// and in the last group of a block that needs more than [`MAX_GROUPS`]).
pub const GROUP_SPREAD: f32 = 8.0;

/// At most this many groups per block (the last one takes every channel left).
pub const MAX_GROUPS: usize = 4;

/// Group sizes are multiples of this (but the last's): the channels of one vector of the core's
/// kernels.
pub const ALIGN: usize = 8;

/// An MBConv block whose expanded tensors are one group in its graph: the expansion's output (before
/// SiLU) and the SiLU's output.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Expanded {
    /// The block's variable prefix under `encoder.`.
    pub block: String,
    /// The expansion convolution's node.
    pub pre: NodeId,
    /// Its SiLU's node.
    pub post: NodeId,
}

/// Per block, its expanded channels in groups; a block not named is one group.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ChannelSplit {
    groups: BTreeMap<String, Vec<Vec<usize>>>,
}

impl ChannelSplit {
    /// The groups of every block in `expanded` from the per-channel ranges of its tensors (see
    /// [`channel_groups`]); blocks left in one group are not named.
    pub fn from_ranges(expanded: &[Expanded], ranges: &Ranges) -> Self {
        let channels = |id: NodeId| (&ranges.channel_lo[id][..], &ranges.channel_hi[id][..]);
        let groups = expanded
            .iter()
            .map(|e| {
                (e.block.clone(), channel_groups(&[channels(e.post), channels(e.pre)], GROUP_SPREAD, MAX_GROUPS, ALIGN))
            })
            .filter(|(_, g)| g.len() > 1)
            .collect();
        Self { groups }
    }

    /// The given groups per block (each must list every expanded channel of its block once).
    pub fn from_groups(groups: BTreeMap<String, Vec<Vec<usize>>>) -> Self {
        Self { groups }
    }

    /// The groups of `block`, if it is split.
    pub fn groups(&self, block: &str) -> Option<&[Vec<usize>]> {
        self.groups.get(block).map(Vec::as_slice)
    }

    /// Groups per split block, for reports.
    pub fn group_counts(&self) -> impl Iterator<Item = (&str, usize)> {
        self.groups.iter().map(|(b, g)| (b.as_str(), g.len()))
    }
}

/// The narrower of two widths, a zero width (a channel that needs no grid) not counting.
fn narrower(a: f32, b: f32) -> f32 {
    match (a > 0.0, b > 0.0) {
        (true, true) => a.min(b),
        (true, false) => a,
        _ => b,
    }
}

/// The width of `[lo, hi]` widened to include 0 (as its int8 grid covers it).
fn width(lo: f32, hi: f32) -> f32 {
    hi.max(0.0) - lo.min(0.0)
}

/// Channels `0..n` in groups for per-group int8 grids, given each channel's range `(lo, hi)` in one or
/// more tensors of `n` channels (the first orders them). Channels are taken narrowest first (in the
/// first tensor); one joins the current group while, in every tensor, the group's range stays within
/// `spread` × the width of the group's narrowest channel there; otherwise it starts the next group,
/// and the `max_groups`-th group takes all that are left. Channels that are always 0 or never seen
/// (empty ranges) need no grid: they go with the narrowest. Then each group but the last takes the
/// next narrowest channels until its size is a multiple of `align` (the core's vector kernels run 8
/// channels at a time). Each group lists its channels in ascending order.
pub fn channel_groups(tensors: &[(&[f32], &[f32])], spread: f32, max_groups: usize, align: usize) -> Vec<Vec<usize>> {
    let Some(&(lo0, hi0)) = tensors.first() else { return Vec::new() };
    let n = lo0.len();
    let range = |t: usize, c: usize| {
        let (lo, hi) = (tensors[t].0[c], tensors[t].1[c]);
        if lo <= hi { (lo.min(0.0), hi.max(0.0)) } else { (0.0, 0.0) }
    };
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| width(lo0[a], hi0[a]).total_cmp(&width(lo0[b], hi0[b])).then(a.cmp(&b)));
    // Where in `order` each group after the first starts; per tensor, the current group's range and
    // its narrowest channel's width.
    let mut starts: Vec<usize> = Vec::new();
    let mut bounds: Vec<(f32, f32, f32)> = Vec::new();
    for (pos, &c) in order.iter().enumerate() {
        let fits = pos > 0
            && (starts.len() + 1 >= max_groups
                || bounds.iter().enumerate().all(|(t, &(lo, hi, narrowest))| {
                    let (clo, chi) = range(t, c);
                    let narrowest = narrower(narrowest, chi - clo);
                    narrowest == 0.0 || hi.max(chi) - lo.min(clo) <= spread * narrowest
                }));
        if fits {
            for (t, b) in bounds.iter_mut().enumerate() {
                let (clo, chi) = range(t, c);
                *b = (b.0.min(clo), b.1.max(chi), narrower(b.2, chi - clo));
            }
        } else {
            if pos > 0 {
                starts.push(pos);
            }
            bounds = (0..tensors.len())
                .map(|t| {
                    let (lo, hi) = range(t, c);
                    (lo, hi, hi - lo)
                })
                .collect();
        }
    }
    let mut starts: Vec<usize> =
        starts.into_iter().map(|s| s.next_multiple_of(align.max(1))).filter(|&s| s < n).collect();
    starts.dedup();
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut from = 0;
    for end in starts.into_iter().chain([n]) {
        let mut g = order[from..end].to_vec();
        g.sort_unstable();
        groups.push(g);
        from = end;
    }
    groups
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn narrow_channels_get_a_grid_of_their_own() {
        // Widths 0.05, 0.15, 0.3, 0.5, 3.9, 10: {0.05, 0.15, 0.3} fit 8 × 0.05; {0.5, 3.9} fit 8 × 0.5.
        let lo = [-0.04, -0.1, -0.15, -0.25, -0.3, -0.3];
        let hi = [0.01, 0.05, 0.15, 0.25, 3.6, 9.7];
        let order = [5, 0, 3, 1, 4, 2];
        let (lo, hi): (Vec<f32>, Vec<f32>) = order.iter().map(|&k| (lo[k], hi[k])).unzip();
        let groups = channel_groups(&[(&lo, &hi)], 8.0, 4, 1);
        // Channel k of the shuffled tensor is original channel order[k].
        let of = |orig: &[usize]| {
            let mut g: Vec<usize> = orig.iter().map(|o| order.iter().position(|k| k == o).unwrap()).collect();
            g.sort_unstable();
            g
        };
        assert_eq!(groups, vec![of(&[0, 1, 2]), of(&[3, 4]), of(&[5])]);
        // Sizes aligned to 2: the first group takes channel 3, the next narrowest; 4 and 5 are left.
        let aligned = channel_groups(&[(&lo, &hi)], 8.0, 4, 2);
        assert_eq!(aligned, vec![of(&[0, 1, 2, 3]), of(&[4, 5])]);
        // Every channel once.
        let mut all: Vec<usize> = groups.concat();
        all.sort_unstable();
        assert_eq!(all, (0..6).collect::<Vec<_>>());
    }

    #[test]
    fn every_tensor_must_fit_and_the_last_group_takes_the_rest() {
        let (lo, hi) = ([-0.1f32, -0.1, -0.1], [0.1f32, 0.2, 0.3]);
        assert_eq!(channel_groups(&[(&lo, &hi)], 8.0, 4, 1), vec![vec![0, 1, 2]]);
        // A second tensor where channel 2 is 100 times wider splits it off.
        let (lo2, hi2) = ([-0.1f32, -0.1, -10.0], [0.1f32, 0.1, 10.0]);
        assert_eq!(channel_groups(&[(&lo, &hi), (&lo2, &hi2)], 8.0, 4, 1), vec![vec![0, 1], vec![2]]);
        assert_eq!(channel_groups(&[(&lo, &hi), (&lo2, &hi2)], 8.0, 1, 1), vec![vec![0, 1, 2]]);
        // Aligned to 2 channels, the first group takes the next narrowest.
        assert_eq!(channel_groups(&[(&lo, &hi), (&lo2, &hi2)], 8.0, 4, 2), vec![vec![0, 1], vec![2]]);
        // The narrowest channel of the second tensor counts, though the first orders the channels:
        // channel 1 is wide in the first and narrow in the second, so it cannot join channel 0.
        let (lo4, hi4) = ([-5.0f32, -0.05, -0.05], [5.0f32, 0.05, 0.05]);
        assert_eq!(channel_groups(&[(&lo, &hi), (&lo4, &hi4)], 8.0, 4, 1), vec![vec![0], vec![1, 2]]);
        // Never-seen channels (empty ranges) join the narrowest group.
        let (lo3, hi3) = ([f32::INFINITY, -1.0], [f32::NEG_INFINITY, 1.0]);
        assert_eq!(channel_groups(&[(&lo3, &hi3)], 8.0, 4, 1), vec![vec![0, 1]]);
    }
}
