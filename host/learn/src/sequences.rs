//! Event sequences in memory for offline training: the rows of some dataset shards (or of a real-world
//! recording) concatenated, split into episodes, with the batch builders the trainer needs — random
//! windows inside episodes for truncated BPTT, and "lanes" that walk every episode from its start for
//! evaluation and feature precomputation.
//!
//! Both domains use this type: simulated rows carry [`SimLabels`] (teacher observation, action and
//! gravity-aligned distance map); real-world rows (M3ED or the synthetic shifted-domain stand-in) have
//! only event stacks and three-band distance maps, which is all the trainer asks of them.

use std::ops::Range;

use rand::Rng;
use tch::{Device, Kind, Tensor};

use crate::dataset::Dataset;
use crate::error::LearnError;
use crate::student::event_input;

/// Labels only simulated rows have.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct SimLabels {
    /// Values per observation.
    pub obs_dim: usize,
    /// Teacher observations, `rows × obs_dim`.
    pub obs: Vec<f32>,
    /// Teacher actions, `rows × 4`.
    pub action: Vec<f32>,
    /// Bins per gravity-aligned distance map.
    pub distance_bins: usize,
    /// Gravity-aligned distance maps, `rows × distance_bins`, m.
    pub distance_map: Vec<f32>,
}

/// Rows of event stacks and three-band maps, grouped in episodes (see the module docs).
#[derive(Clone, Debug, PartialEq, Default)]
pub struct EventSequences {
    /// Event stack height, width, channels.
    pub hwc: [usize; 3],
    /// Event counts, `rows × H × W × C`.
    pub events: Vec<u16>,
    /// Values per three-band map.
    pub band_len: usize,
    /// Three-band camera distance maps, `rows × band_len`, m.
    pub band_map: Vec<f32>,
    /// Row ranges of the episodes, in order; every row belongs to exactly one.
    pub episodes: Vec<Range<usize>>,
    /// Simulation labels (absent for real-world data).
    pub sim: Option<SimLabels>,
}

impl EventSequences {
    /// The rows of shards `shards` of `ds` (labels kept when `with_labels`); episodes never span shards.
    pub fn from_dataset(ds: &Dataset, shards: &[usize], with_labels: bool) -> Result<Self, LearnError> {
        let s = &ds.manifest.shapes;
        let mut out = Self {
            hwc: s.events_hwc,
            band_len: s.band_map_len,
            sim: with_labels.then(|| SimLabels {
                obs_dim: s.obs_dim,
                distance_bins: s.distance_bins,
                ..Default::default()
            }),
            ..Default::default()
        };
        for &i in shards {
            let shard = ds.shard(i)?;
            let base = out.rows();
            let mut start = 0;
            for r in 1..=shard.len() {
                if r == shard.len() || shard.episode[r] != shard.episode[r - 1] {
                    out.episodes.push(base + start..base + r);
                    start = r;
                }
            }
            out.events.extend_from_slice(&shard.events);
            out.band_map.extend_from_slice(&shard.band_map);
            if let Some(l) = &mut out.sim {
                l.obs.extend_from_slice(&shard.obs);
                l.action.extend_from_slice(&shard.action);
                l.distance_map.extend_from_slice(&shard.distance_map);
            }
        }
        Ok(out)
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.events.len() / self.stack_len().max(1)
    }

    /// Values per event stack.
    pub fn stack_len(&self) -> usize {
        self.hwc.iter().product()
    }

    /// `n` random training windows of `burn_in + labelled` ticks, as `ticks[t][window]`. The last
    /// `labelled` rows of a window lie inside one episode, uniform over the episodes' rows that can
    /// begin them, so every row of an episode of at least `labelled` rows can be a label, its first
    /// rows included. Burn-in ticks before the episode's first row are `None` (padding); with the
    /// state reset at that row ([`keep_mask`]), a window labelling an episode's first rows starts
    /// from the fresh state that every flight starts from.
    pub fn windows(
        &self,
        burn_in: usize,
        labelled: usize,
        n: usize,
        rng: &mut impl Rng,
    ) -> Result<Vec<Vec<Option<usize>>>, LearnError> {
        let labelled = labelled.max(1);
        let valid: Vec<(usize, usize)> =
            self.episodes.iter().filter(|e| e.len() >= labelled).map(|e| (e.start, e.len() - labelled + 1)).collect();
        let total: usize = valid.iter().map(|v| v.1).sum();
        if total == 0 {
            let longest = self.episodes.iter().map(ExactSizeIterator::len).max().unwrap_or(0);
            return Err(LearnError::Data {
                path: "<training set>".into(),
                why: format!("no episode has {labelled} rows for a training window (longest: {longest})"),
            });
        }
        // (episode start, first labelled row) of each window.
        let firsts: Vec<(usize, usize)> = (0..n)
            .map(|_| {
                let mut k = rng.random_range(0..total);
                for &(start, count) in &valid {
                    if k < count {
                        return (start, start + k);
                    }
                    k -= count;
                }
                unreachable!("k < total")
            })
            .collect();
        Ok((0..burn_in + labelled)
            .map(|t| firsts.iter().map(|&(ep, first)| (first + t).checked_sub(burn_in).filter(|&r| r >= ep)).collect())
            .collect())
    }

    /// Encoder input for `rows` (`None` = a padding lane of zeros): `[B, C, H, W]` float.
    pub fn event_batch(&self, rows: &[Option<usize>], clip: u16, device: Device) -> Tensor {
        let n = self.stack_len();
        let mut x = vec![0.0f32; rows.len() * n];
        for (dst, row) in x.chunks_exact_mut(n).zip(rows) {
            if let Some(r) = *row {
                for (d, &c) in dst.iter_mut().zip(&self.events[r * n..(r + 1) * n]) {
                    *d = event_input(c, clip);
                }
            }
        }
        let [h, w, c] = self.hwc.map(|v| v as i64);
        Tensor::from_slice(&x).view([rows.len() as i64, h, w, c]).permute([0, 3, 1, 2]).contiguous().to_device(device)
    }

    /// Whether `row` starts an episode.
    pub fn starts_episode(&self, row: usize) -> bool {
        self.episodes.binary_search_by_key(&row, |e| e.start).is_ok()
    }

    /// Every episode from its first row, spread over `n_lanes` batch lanes: tick `t` of lane `l` is
    /// `ticks[t][l]` (`None` once the lane has run out). Episodes go longest first to the lane with
    /// the fewest rows, so the lanes end close together.
    pub fn lanes(&self, n_lanes: usize) -> Vec<Vec<Option<usize>>> {
        let n_lanes = n_lanes.max(1);
        let mut order: Vec<&Range<usize>> = self.episodes.iter().collect();
        order.sort_by_key(|e| std::cmp::Reverse(e.len()));
        let mut lanes: Vec<Vec<usize>> = vec![Vec::new(); n_lanes];
        for e in order {
            let shortest = lanes.iter_mut().min_by_key(|l| l.len()).expect("n_lanes ≥ 1");
            shortest.extend(e.clone());
        }
        let ticks = lanes.iter().map(Vec::len).max().unwrap_or(0);
        (0..ticks).map(|t| lanes.iter().map(|l| l.get(t).copied()).collect()).collect()
    }
}

/// Rows `rows` of the row-major `data` with `dim` values per row as a `[B, dim]` float tensor
/// (`None` = zeros).
pub fn gather(data: &[f32], dim: usize, rows: &[Option<usize>], device: Device) -> Tensor {
    Tensor::from_slice(&gather_rows(data, dim, rows)).view([rows.len() as i64, dim as i64]).to_device(device)
}

/// Rows `rows` of the row-major `data` with `dim` values per row, concatenated (`None` = zeros).
pub fn gather_rows(data: &[f32], dim: usize, rows: &[Option<usize>]) -> Vec<f32> {
    let mut out = vec![0.0f32; rows.len() * dim];
    for (dst, row) in out.chunks_exact_mut(dim).zip(rows) {
        if let Some(r) = *row {
            dst.copy_from_slice(&data[r * dim..(r + 1) * dim]);
        }
    }
    out
}

/// `[B]` floats: 1 where the lane continues its sequence, 0 where it starts one (or is padding).
pub fn keep_mask(seqs: &EventSequences, rows: &[Option<usize>], device: Device) -> Tensor {
    let keep: Vec<f32> = rows.iter().map(|r| r.map_or(0.0, |r| f32::from(u8::from(!seqs.starts_episode(r))))).collect();
    Tensor::from_slice(&keep).to_kind(Kind::Float).to_device(device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn seqs(lengths: &[usize]) -> EventSequences {
        let mut s = EventSequences { hwc: [1, 2, 2], band_len: 1, ..Default::default() };
        for &n in lengths {
            let start = s.rows();
            s.episodes.push(start..start + n);
            for r in start..start + n {
                s.events.extend([r as u16, 0, 1, 30]);
                s.band_map.push(r as f32);
            }
        }
        s
    }

    #[test]
    fn windows_label_every_row_and_pad_before_the_episode() {
        let s = seqs(&[3, 10, 5]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (burn_in, labelled) = (2, 4);
        let ticks = s.windows(burn_in, labelled, 4000, &mut rng).unwrap();
        assert_eq!(ticks.len(), burn_in + labelled);
        // Labelled rows start anywhere an episode of ≥ 4 rows has 4 rows left: 3..=9 in the second
        // episode (rows 3..13), 13..=14 in the third (rows 13..18); the first episode is too short.
        let mut firsts: Vec<usize> = ticks[burn_in].iter().map(|r| r.unwrap()).collect();
        firsts.sort_unstable();
        firsts.dedup();
        assert_eq!(firsts, [3, 4, 5, 6, 7, 8, 9, 13, 14]);
        for w in 0..4000 {
            let rows: Vec<Option<usize>> = ticks.iter().map(|t| t[w]).collect();
            let first = rows[burn_in].unwrap();
            let episode = s.episodes.iter().find(|e| e.contains(&first)).unwrap();
            for (t, row) in rows.iter().enumerate() {
                // Consecutive rows of the episode, padding before its first row, never another episode's.
                let want = (first + t).checked_sub(burn_in).filter(|r| episode.contains(r));
                assert_eq!(*row, want, "window {w} tick {t}");
            }
            // A window labelling the episode's first row pads its whole burn-in; the state resets there.
            if first == episode.start {
                assert!(rows[..burn_in].iter().all(Option::is_none));
                assert_eq!(Vec::<f32>::try_from(&keep_mask(&s, &rows[burn_in..=burn_in], Device::Cpu)).unwrap(), [0.0]);
            }
        }
        assert!(s.windows(0, 11, 1, &mut rng).unwrap_err().to_string().contains("longest: 10"));
    }

    #[test]
    fn lanes_walk_every_episode_from_its_start_once() {
        let s = seqs(&[3, 10, 5, 4]);
        let ticks = s.lanes(2);
        // Longest first to the shorter lane: lane 0 = [10], lane 1 = [5, 4, 3].
        assert_eq!(ticks.len(), 12);
        let mut rows: Vec<usize> = ticks.iter().flatten().flatten().copied().collect();
        rows.sort_unstable();
        assert_eq!(rows, (0..22).collect::<Vec<_>>());
        let lane0: Vec<usize> = ticks.iter().filter_map(|t| t[0]).collect();
        assert_eq!(&lane0[..10], &(3..13).collect::<Vec<_>>()[..], "the longest episode first, in order");
        let keep = keep_mask(&s, &ticks[0], Device::Cpu);
        assert_eq!(Vec::<f32>::try_from(&keep).unwrap(), [0.0, 0.0], "both lanes start an episode");
    }

    #[test]
    fn event_batch_is_channels_first_and_clipped() {
        let s = seqs(&[2]);
        let x = s.event_batch(&[Some(1), None], 8, Device::Cpu);
        assert_eq!(x.size(), [2, 2, 1, 2], "B, C, H, W");
        // Row 1 in HWC: pixel 0 = [1, 0], pixel 1 = [1, 30]; channels first: [1, 1 | 0, 30] / 8,
        // clipped at 1.
        let v: Vec<f32> = Vec::try_from(x.flatten(0, -1)).unwrap();
        assert_eq!(&v[..4], [1.0 / 8.0, 1.0 / 8.0, 0.0, 1.0]);
        assert!(v[4..].iter().all(|&z| z == 0.0), "padding lane");
    }
}
