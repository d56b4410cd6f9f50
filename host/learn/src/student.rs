//! The student networks of the paper's appendix, as tch modules with their shapes in the docs:
//!
//! - **event encoder F_S** ([`EventEncoder`]): an EfficientNet-style stem and MBConv stages (expansion
//!   1×1 conv, depthwise k×k conv, optional squeeze-excite, projection 1×1 conv; BatchNorm after every
//!   conv so export can fold it), ConvGRU layers after the configured stages (paper: 3 and 4), global
//!   average pooling and a 2-layer projection MLP: `[B, 2·bins, H, W] → h_S [B, feature_dim]`;
//! - **approximate student F̂_S** ([`approximate_student`]): a 3-layer MLP on the teacher observation,
//!   `[B, obs_dim] → ĥ_S [B, feature_dim]`;
//! - **shared action decoder A** ([`ActionDecoder`]): vector layers for the command, the previous action
//!   and (by ablation level) the state, a fusion layer over `[h, vectors]`, a 2-layer head and tanh:
//!   `(h [B, feature_dim], obs [B, obs_dim]) → a [B, 4]`;
//! - **auxiliary decoders D and D_o** ([`aux_decoder`]): 4-layer MLPs from h to the three-band camera
//!   map and to the gravity-aligned distance map.
//!
//! [`StudentConfig`] describes all of them; the trainer builds from it and the exporter walks it.

use serde::{Deserialize, Serialize};
use tch::nn::{self, ModuleT};
use tch::{Kind, Tensor};

use crate::mlp::{Mlp, MlpSpec, OutputActivation};

/// EfficientNet-B0's MBConv stages: (expansion, kernel, stride, output channels, repeats).
pub const B0_STAGES: [(usize, usize, usize, usize, usize); 7] = [
    (1, 3, 1, 16, 1),
    (6, 3, 2, 24, 2),
    (6, 5, 2, 40, 2),
    (6, 3, 2, 80, 3),
    (6, 5, 1, 112, 3),
    (6, 5, 2, 192, 4),
    (6, 3, 1, 320, 1),
];
/// Output channels of B0's stem (3×3, stride 2).
pub const B0_STEM: usize = 32;

/// Stride of B0's stem convolution.
const B0_STEM_STRIDE: usize = 2;

/// Fewest values per channel the encoder's batch norm may normalise over in a training batch (batch
/// lanes × the smallest map's pixels): at 2 every normalised output is ±1, and where the two values
/// nearly coincide its gradient grows as 1/√ε, ×300 per layer (the first offline update of 12×16
/// stacks in two-sequence batches reached a gradient norm of 5·10¹² and overflowed at width 0.75).
pub const MIN_BATCH_NORM_VALUES: usize = 8;

/// Which state values the action decoder sees besides command and previous action (the paper's
/// ablation levels).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateInputs {
    /// No state vector.
    None,
    /// Height and attitude only.
    NoVelocities,
    /// Height, attitude and angular velocity.
    NoLinearVelocity,
    /// Height, attitude and linear velocity.
    NoAngularVelocity,
    /// Height, attitude, linear and angular velocity.
    Full,
}

impl StateInputs {
    /// Indices into the teacher observation (`evpilot_sim::observation`).
    pub fn obs_indices(self) -> Vec<usize> {
        use evpilot_sim::observation::{HEIGHT, OMEGA_BODY, ROTATION, VEL_WORLD};
        let attitude = std::iter::once(HEIGHT).chain(ROTATION..ROTATION + 9);
        let (vel, omega) = (VEL_WORLD..VEL_WORLD + 3, OMEGA_BODY..OMEGA_BODY + 3);
        match self {
            Self::None => Vec::new(),
            Self::NoVelocities => attitude.collect(),
            Self::NoLinearVelocity => attitude.chain(omega).collect(),
            Self::NoAngularVelocity => attitude.chain(vel).collect(),
            Self::Full => attitude.chain(vel).chain(omega).collect(),
        }
    }
}

/// Sizes of every student network (the `[student]` section).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StudentConfig {
    /// Width multiplier of the EfficientNet channels (B0: 1.0); rounded to multiples of 8.
    pub width_mult: f64,
    /// Depth multiplier of the stage repeats (B0: 1.0); rounded up.
    pub depth_mult: f64,
    /// How many of B0's 7 stages to use.
    pub stages: usize,
    /// Squeeze-and-excitation in the MBConv blocks.
    pub squeeze_excite: bool,
    /// 1-based stages after which a ConvGRU runs (paper: 3 and 4).
    pub conv_gru_after: Vec<usize>,
    /// Width of h_S and ĥ_S.
    pub feature_dim: usize,
    /// Hidden width of the 2-layer projection MLP.
    pub projection_hidden: usize,
    /// Hidden widths of the approximate student (2 hidden = 3 layers).
    pub approx_hidden: Vec<usize>,
    /// Width of each vector layer of the action decoder.
    pub vector_width: usize,
    /// Width of the fusion layer.
    pub fusion_width: usize,
    /// Hidden width of the 2-layer head.
    pub head_hidden: usize,
    /// State inputs of the action decoder.
    pub state: StateInputs,
    /// Hidden widths of the auxiliary decoders (3 hidden = 4 layers).
    pub aux_hidden: Vec<usize>,
    /// Event counts are clipped to this and divided by it before the encoder (input in [0, 1]).
    pub event_clip: u16,
}

impl Default for StudentConfig {
    /// The paper's sizes: EfficientNet-B0 with ConvGRUs after stages 3 and 4.
    fn default() -> Self {
        Self {
            width_mult: 1.0,
            depth_mult: 1.0,
            stages: 7,
            squeeze_excite: true,
            conv_gru_after: vec![3, 4],
            feature_dim: 256,
            projection_hidden: 512,
            approx_hidden: vec![256, 256],
            vector_width: 64,
            fusion_width: 256,
            head_hidden: 128,
            state: StateInputs::Full,
            aux_hidden: vec![256, 256, 256],
            event_clip: 8,
        }
    }
}

/// One MBConv stage after scaling: (expansion, kernel, stride, output channels, repeats).
pub type StageSpec = (usize, usize, usize, usize, usize);

/// One MBConv block of the encoder, in order (what [`EventEncoder`] builds and the exporter walks).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BlockSpec {
    /// Variable prefix under `encoder.` (`s{stage}b{k}`).
    pub name: String,
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Expansion factor of the 1×1 expansion (1: none).
    pub expansion: usize,
    /// Depthwise kernel size.
    pub kernel: usize,
    /// Depthwise stride.
    pub stride: usize,
    /// Residual connection (stride 1 and `c_in == c_out`).
    pub residual: bool,
    /// The ConvGRU after this block, if its stage has one and this block ends the stage
    /// (`gru{stage}`).
    pub gru: Option<String>,
}

impl StudentConfig {
    /// Channels `c` scaled by the width multiplier, rounded to a multiple of 8 (at least 8), as
    /// EfficientNet's `round_filters`.
    pub fn channels(&self, c: usize) -> usize {
        let scaled = c as f64 * self.width_mult;
        let rounded = ((scaled + 4.0) / 8.0).floor() * 8.0;
        let rounded = if rounded < 0.9 * scaled { rounded + 8.0 } else { rounded };
        (rounded as usize).max(8)
    }

    /// The scaled stages in use.
    pub fn stage_specs(&self) -> Vec<StageSpec> {
        B0_STAGES
            .iter()
            .take(self.stages)
            .map(|&(e, k, s, c, r)| (e, k, s, self.channels(c), (r as f64 * self.depth_mult).ceil().max(1.0) as usize))
            .collect()
    }

    /// The encoder's MBConv blocks in order, for event stacks after a stem of [`B0_STEM`] scaled
    /// channels.
    pub fn blocks(&self) -> Vec<BlockSpec> {
        let mut c_in = self.channels(B0_STEM);
        let mut blocks = Vec::new();
        for (s, (expansion, kernel, stride, c_out, repeats)) in self.stage_specs().into_iter().enumerate() {
            let stage = s + 1;
            for r in 0..repeats {
                let stride = if r == 0 { stride } else { 1 };
                let gru = (r + 1 == repeats && self.conv_gru_after.contains(&stage)).then(|| format!("gru{stage}"));
                let residual = stride == 1 && c_in == c_out;
                blocks.push(BlockSpec {
                    name: format!("s{stage}b{r}"),
                    c_in,
                    c_out,
                    expansion,
                    kernel,
                    stride,
                    residual,
                    gru,
                });
                c_in = c_out;
            }
        }
        blocks
    }

    /// Height and width of the encoder's smallest feature map on `height × width` event stacks: the
    /// stem and every strided depthwise convolution (padding k / 2) halve them, rounding up.
    pub fn smallest_map(&self, height: usize, width: usize) -> [usize; 2] {
        let strides = std::iter::once(B0_STEM_STRIDE).chain(self.blocks().into_iter().map(|b| b.stride));
        strides.fold([height, width], |[h, w], s| [h.div_ceil(s), w.div_ceil(s)])
    }

    /// Checks that training batches of `batch` sequences give the encoder's batch norm at least
    /// [`MIN_BATCH_NORM_VALUES`] values per channel on `height × width` event stacks; the error names
    /// `field`, the config field that sets `batch`.
    pub fn check_batch_norm(
        &self,
        field: &'static str,
        batch: usize,
        height: usize,
        width: usize,
    ) -> Result<(), crate::LearnError> {
        let map = self.smallest_map(height, width);
        if batch * map[0] * map[1] >= MIN_BATCH_NORM_VALUES {
            return Ok(());
        }
        Err(crate::LearnError::BatchNormValues {
            field,
            batch,
            map,
            stack: [height, width],
            min: MIN_BATCH_NORM_VALUES,
        })
    }

    /// Checks ranges; errors name the field.
    pub fn validate(&self) -> Result<(), crate::LearnError> {
        let bad = |field, value: String, allowed| Err(crate::LearnError::Hyper { field, value, allowed });
        if !(self.width_mult > 0.0 && self.width_mult <= 4.0) {
            return bad("student.width_mult", self.width_mult.to_string(), "(0, 4]");
        }
        if !(self.depth_mult > 0.0 && self.depth_mult <= 4.0) {
            return bad("student.depth_mult", self.depth_mult.to_string(), "(0, 4]");
        }
        if !(1..=7).contains(&self.stages) {
            return bad("student.stages", self.stages.to_string(), "1 ..= 7");
        }
        if self.conv_gru_after.iter().any(|&s| s == 0 || s > self.stages) {
            return bad("student.conv_gru_after", format!("{:?}", self.conv_gru_after), "stages in 1 ..= stages");
        }
        if self.event_clip == 0 {
            return bad("student.event_clip", "0".into(), "≥ 1");
        }
        let widths = [self.feature_dim, self.projection_hidden, self.vector_width, self.fusion_width, self.head_hidden];
        if widths.contains(&0) || self.approx_hidden.contains(&0) || self.aux_hidden.contains(&0) {
            return bad("student widths", format!("{widths:?}"), "every width ≥ 1");
        }
        Ok(())
    }
}

/// Conv (no bias) + BatchNorm.
#[derive(Debug)]
struct ConvBn {
    conv: nn::Conv2D,
    bn: nn::BatchNorm,
}

impl ConvBn {
    fn new(p: &nn::Path, c_in: usize, c_out: usize, k: usize, stride: usize, groups: usize) -> Self {
        let cfg = nn::ConvConfig {
            stride: stride as i64,
            padding: (k / 2) as i64,
            groups: groups as i64,
            bias: false,
            ..Default::default()
        };
        Self {
            conv: nn::conv2d(p / "conv", c_in as i64, c_out as i64, k as i64, cfg),
            bn: nn::batch_norm2d(p / "bn", c_out as i64, Default::default()),
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        self.bn.forward_t(&x.apply(&self.conv), train)
    }
}

/// MBConv: expand 1×1 → depthwise k×k (stride) → squeeze-excite → project 1×1; residual when the shape
/// is kept. SiLU activations.
#[derive(Debug)]
struct MbConv {
    expand: Option<ConvBn>,
    depthwise: ConvBn,
    se: Option<(nn::Conv2D, nn::Conv2D)>,
    project: ConvBn,
    residual: bool,
}

impl MbConv {
    fn new(p: &nn::Path, b: &BlockSpec, se: bool) -> Self {
        let (c_in, c_out) = (b.c_in, b.c_out);
        let mid = c_in * b.expansion;
        let expand = (b.expansion != 1).then(|| ConvBn::new(&(p / "expand"), c_in, mid, 1, 1, 1));
        let depthwise = ConvBn::new(&(p / "depthwise"), mid, mid, b.kernel, b.stride, mid);
        let se = se.then(|| {
            let squeezed = (c_in / 4).max(1) as i64;
            let c = nn::ConvConfig::default();
            (
                nn::conv2d(p / "se_reduce", mid as i64, squeezed, 1, c),
                nn::conv2d(p / "se_expand", squeezed, mid as i64, 1, c),
            )
        });
        let project = ConvBn::new(&(p / "project"), mid, c_out, 1, 1, 1);
        Self { expand, depthwise, se, project, residual: b.residual }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let mut h = match &self.expand {
            Some(e) => e.forward_t(x, train).silu(),
            None => x.shallow_clone(),
        };
        h = self.depthwise.forward_t(&h, train).silu();
        if let Some((reduce, expand)) = &self.se {
            let s = h.adaptive_avg_pool2d([1, 1]).apply(reduce).silu().apply(expand).sigmoid();
            h *= s;
        }
        let out = self.project.forward_t(&h, train);
        if self.residual { out + x } else { out }
    }
}

/// Convolutional GRU (Ballas et al.): gates `z, r = σ(W * [x, h])`, candidate `h̃ = tanh(U * [x, r ⊙ h])`,
/// `h' = (1 − z) ⊙ h + z ⊙ h̃`, 3×3 convolutions; the hidden state has the input's shape.
#[derive(Debug)]
struct ConvGru {
    gates: nn::Conv2D,
    candidate: nn::Conv2D,
}

impl ConvGru {
    fn new(p: &nn::Path, channels: usize) -> Self {
        let c = channels as i64;
        let cfg = nn::ConvConfig { padding: 1, ..Default::default() };
        Self {
            gates: nn::conv2d(p / "gates", 2 * c, 2 * c, 3, cfg),
            candidate: nn::conv2d(p / "candidate", 2 * c, c, 3, cfg),
        }
    }

    fn step(&self, x: &Tensor, h: Option<&Tensor>) -> Tensor {
        let h = h.map_or_else(|| x.zeros_like(), Tensor::shallow_clone);
        let g = Tensor::cat(&[x, &h], 1).apply(&self.gates).sigmoid();
        let zr = g.chunk(2, 1);
        let (z, r) = (&zr[0], &zr[1]);
        let cand = Tensor::cat(&[x, &(r * &h)], 1).apply(&self.candidate).tanh();
        (1.0 - z) * &h + z * cand
    }
}

/// Recurrent state of an [`EventEncoder`]: one hidden tensor per ConvGRU (`None` before the first step).
#[derive(Debug, Default)]
pub struct EncoderState {
    /// Hidden states in ConvGRU order.
    pub hidden: Vec<Option<Tensor>>,
}

impl EncoderState {
    /// Zeroes the state of the batch lanes where `keep` (`[B]`, 0 or 1) is 0: those lanes start a new
    /// sequence.
    pub fn reset_lanes(&mut self, keep: &Tensor) {
        for h in self.hidden.iter_mut().flatten() {
            *h = &*h * keep.to_device(h.device()).view([-1, 1, 1, 1]);
        }
    }

    /// Cuts the gradient history (truncated BPTT) while keeping the values.
    pub fn detach(&mut self) {
        for h in self.hidden.iter_mut().flatten() {
            *h = h.detach();
        }
    }
}

/// The event encoder F_S: `[B, in_channels, H, W] → [B, feature_dim]` (see the module docs).
#[derive(Debug)]
pub struct EventEncoder {
    stem: ConvBn,
    /// Blocks, each with the ConvGRU that follows it (if any).
    blocks: Vec<(MbConv, Option<ConvGru>)>,
    /// Number of ConvGRUs.
    n_grus: usize,
    proj1: nn::Linear,
    proj2: nn::Linear,
}

impl EventEncoder {
    /// Builds F_S under `p` for event stacks of `in_channels` channels.
    pub fn new(p: &nn::Path, cfg: &StudentConfig, in_channels: usize) -> Self {
        let stem_c = cfg.channels(B0_STEM);
        let stem = ConvBn::new(&(p / "stem"), in_channels, stem_c, 3, B0_STEM_STRIDE, 1);
        let specs = cfg.blocks();
        let c_in = specs.last().map_or(stem_c, |b| b.c_out);
        let blocks: Vec<(MbConv, Option<ConvGru>)> = specs
            .iter()
            .map(|b| {
                let block = MbConv::new(&(p / b.name.as_str()), b, cfg.squeeze_excite);
                (block, b.gru.as_ref().map(|g| ConvGru::new(&(p / g.as_str()), b.c_out)))
            })
            .collect();
        let n_grus = blocks.iter().filter(|(_, g)| g.is_some()).count();
        let proj1 = nn::linear(p / "proj1", c_in as i64, cfg.projection_hidden as i64, Default::default());
        let proj2 = nn::linear(p / "proj2", cfg.projection_hidden as i64, cfg.feature_dim as i64, Default::default());
        Self { stem, blocks, n_grus, proj1, proj2 }
    }

    /// A fresh recurrent state.
    pub fn initial_state(&self) -> EncoderState {
        EncoderState { hidden: (0..self.n_grus).map(|_| None).collect() }
    }

    /// One time step: event stacks `x` (`[B, C, H, W]`, float) → h_S `[B, feature_dim]`, advancing
    /// `state`.
    pub fn forward_t(&self, x: &Tensor, state: &mut EncoderState, train: bool) -> Tensor {
        let mut h = self.stem.forward_t(x, train).silu();
        let mut gru = 0;
        for (block, conv_gru) in &self.blocks {
            h = block.forward_t(&h, train);
            if let Some(g) = conv_gru {
                let new = g.step(&h, state.hidden[gru].as_ref());
                state.hidden[gru] = Some(new.shallow_clone());
                gru += 1;
                h = new;
            }
        }
        let pooled = h.mean_dim([2i64, 3].as_slice(), false, Kind::Float);
        pooled.apply(&self.proj1).relu().apply(&self.proj2)
    }
}

/// The encoder input for event counts: `min(count, clip) / clip`.
pub fn event_input(count: u16, clip: u16) -> f32 {
    f32::from(count.min(clip)) / f32::from(clip)
}

/// F̂_S: the approximate student MLP spec (`obs_dim → approx_hidden → feature_dim`).
pub fn approximate_student(cfg: &StudentConfig, obs_dim: usize) -> MlpSpec {
    MlpSpec {
        input: obs_dim,
        hidden: cfg.approx_hidden.clone(),
        output: cfg.feature_dim,
        activation: OutputActivation::Identity,
    }
}

/// An auxiliary decoder spec (`feature_dim → aux_hidden → out`, 4 layers with the defaults).
pub fn aux_decoder(cfg: &StudentConfig, out: usize) -> MlpSpec {
    MlpSpec {
        input: cfg.feature_dim,
        hidden: cfg.aux_hidden.clone(),
        output: out,
        activation: OutputActivation::Identity,
    }
}

/// The shared action decoder A: `(h [B, feature_dim], obs [B, obs_dim]) → [B, 4]` in [-1, 1].
#[derive(Debug)]
pub struct ActionDecoder {
    command: nn::Linear,
    prev_action: nn::Linear,
    state: Option<(nn::Linear, Tensor)>,
    fusion: nn::Linear,
    head1: nn::Linear,
    head2: nn::Linear,
}

impl ActionDecoder {
    /// Builds A under `p`.
    pub fn new(p: &nn::Path, cfg: &StudentConfig) -> Self {
        let v = cfg.vector_width as i64;
        let lin = |name: &str, i: i64, o: i64| nn::linear(p / name, i, o, Default::default());
        let idx = cfg.state.obs_indices();
        let state = (!idx.is_empty()).then(|| {
            let t = Tensor::from_slice(&idx.iter().map(|&i| i as i64).collect::<Vec<_>>());
            (lin("state", idx.len() as i64, v), t)
        });
        let n_vec = 2 + i64::from(state.is_some());
        Self {
            command: lin("command", 3, v),
            prev_action: lin("prev_action", 4, v),
            state,
            fusion: lin("fusion", cfg.feature_dim as i64 + n_vec * v, cfg.fusion_width as i64),
            head1: lin("head1", cfg.fusion_width as i64, cfg.head_hidden as i64),
            head2: lin("head2", cfg.head_hidden as i64, 4),
        }
    }

    /// The action for features `h` and teacher observations `obs` (command, previous action and state
    /// are read from `obs` at their `evpilot_sim::observation` offsets).
    pub fn forward(&self, h: &Tensor, obs: &Tensor) -> Tensor {
        use evpilot_sim::observation::{CMD_BODY, PREV_ACTION};
        let cmd = obs.narrow(1, CMD_BODY as i64, 3).apply(&self.command).relu();
        let prev = obs.narrow(1, PREV_ACTION as i64, 4).apply(&self.prev_action).relu();
        let mut parts = vec![h.shallow_clone(), cmd, prev];
        if let Some((lin, idx)) = &self.state {
            parts.push(obs.index_select(1, &idx.to_device(obs.device())).apply(lin).relu());
        }
        Tensor::cat(&parts, 1).apply(&self.fusion).relu().apply(&self.head1).relu().apply(&self.head2).tanh()
    }
}

/// All student networks in one var store.
#[derive(Debug)]
pub struct StudentNets {
    /// Variables (`encoder.*`, `approx.*`, `decoder.*`, `aux_band.*`, `aux_sim.*`).
    pub vs: nn::VarStore,
    /// F_S.
    pub encoder: EventEncoder,
    /// F̂_S.
    pub approx: Mlp,
    /// A.
    pub decoder: ActionDecoder,
    /// D (three-band camera maps).
    pub aux_band: Mlp,
    /// D_o (gravity-aligned sim maps).
    pub aux_sim: Mlp,
}

impl StudentNets {
    /// Builds every network for `in_channels`-channel stacks, `obs_dim` observations, `band_len`
    /// three-band values and `sim_bins` distance-map bins.
    pub fn new(
        cfg: &StudentConfig,
        in_channels: usize,
        obs_dim: usize,
        band_len: usize,
        sim_bins: usize,
        device: tch::Device,
    ) -> Self {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let encoder = EventEncoder::new(&(&root / "encoder"), cfg, in_channels);
        let approx = Mlp::new(&(&root / "approx"), &approximate_student(cfg, obs_dim), 1.0);
        let decoder = ActionDecoder::new(&(&root / "decoder"), cfg);
        let aux_band = Mlp::new(&(&root / "aux_band"), &aux_decoder(cfg, band_len), 1.0);
        let aux_sim = Mlp::new(&(&root / "aux_sim"), &aux_decoder(cfg, sim_bins), 1.0);
        Self { vs, encoder, approx, decoder, aux_band, aux_sim }
    }

    /// Number of trainable values.
    pub fn parameters(&self) -> i64 {
        self.vs.trainable_variables().iter().map(Tensor::numel).sum::<usize>() as i64
    }
}

/// A student small enough for tests: 3 stages at width 0.25, ConvGRUs after stages 2 and 3, h_S of 8.
#[cfg(test)]
pub(crate) fn tiny_config() -> StudentConfig {
    StudentConfig {
        width_mult: 0.25,
        stages: 3,
        conv_gru_after: vec![2, 3],
        feature_dim: 8,
        projection_hidden: 16,
        approx_hidden: vec![16],
        aux_hidden: vec![16],
        ..StudentConfig::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;
    use tch::nn::Module;

    /// Output shapes of (F_S, A, F̂_S, D, D_o) for a batch of 2, and the parameter count.
    fn shapes(cfg: &StudentConfig, h: i64, w: i64) -> (Vec<Vec<i64>>, i64) {
        let nets = crate::with_torch_seed(1, || StudentNets::new(cfg, 4, 33, 24, 10, Device::Cpu));
        let x = Tensor::zeros([2, 4, h, w], (Kind::Float, Device::Cpu));
        let obs = Tensor::zeros([2, 33], (Kind::Float, Device::Cpu));
        let mut state = nets.encoder.initial_state();
        let h1 = tch::no_grad(|| nets.encoder.forward_t(&x, &mut state, false));
        let h2 = tch::no_grad(|| nets.encoder.forward_t(&x, &mut state, false));
        assert!(state.hidden.iter().all(Option::is_some), "every ConvGRU carries state");
        let a = tch::no_grad(|| nets.decoder.forward(&h2, &obs));
        let approx = tch::no_grad(|| nets.approx.forward(&obs));
        let band = tch::no_grad(|| nets.aux_band.forward(&h1));
        let sim = tch::no_grad(|| nets.aux_sim.forward(&h1));
        (vec![h2.size(), a.size(), approx.size(), band.size(), sim.size()], nets.parameters())
    }

    #[test]
    fn the_smallest_map_is_the_encoders_last_feature_map_and_bounds_the_batch() {
        let quick = StudentConfig { width_mult: 0.25, depth_mult: 0.34, stages: 5, ..Default::default() };
        let vs = nn::VarStore::new(Device::Cpu);
        for (cfg, [h, w]) in
            [(&quick, [12, 16]), (&quick, [36, 48]), (&quick, [13, 17]), (&StudentConfig::default(), [160, 213])]
        {
            let enc = EventEncoder::new(&vs.root(), cfg, 2);
            let x = Tensor::zeros([1, 2, h as i64, w as i64], (Kind::Float, Device::Cpu));
            let out = tch::no_grad(|| {
                let x = enc.stem.forward_t(&x, false);
                enc.blocks.iter().fold(x, |x, (block, _)| block.forward_t(&x, false))
            });
            let want = cfg.smallest_map(h, w);
            assert_eq!(out.size()[2..], [want[0] as i64, want[1] as i64], "{h}×{w}");
        }
        assert_eq!(quick.smallest_map(12, 16), [1, 1]);
        let err = quick.check_batch_norm("offline.batch_sequences", 2, 12, 16).unwrap_err().to_string();
        assert!(err.contains("offline.batch_sequences = 2") && err.contains("1×1") && err.contains("12×16"), "{err}");
        quick.check_batch_norm("offline.batch_sequences", MIN_BATCH_NORM_VALUES, 12, 16).unwrap();
        quick.check_batch_norm("dagger.batch_sequences", 1, 36, 48).unwrap();
        assert!(quick.check_batch_norm("dagger.batch_sequences", 1, 24, 32).is_err());
    }

    #[test]
    fn paper_preset_is_efficientnet_b0_sized_with_two_conv_grus() {
        let cfg = StudentConfig::default();
        let specs = cfg.stage_specs();
        assert_eq!(specs.iter().map(|s| s.4).sum::<usize>(), 16, "B0 has 16 MBConv blocks");
        assert_eq!(specs.last().map(|s| s.3), Some(320));
        let (out, params) = shapes(&cfg, 160, 213);
        assert_eq!(out, [vec![2, 256], vec![2, 4], vec![2, 256], vec![2, 24], vec![2, 10]]);
        // B0 without its classifier and 1280-channel head has ≈ 3.6 M parameters; the ConvGRUs after
        // stages 3 and 4 add 9·(80·80 + 80·40) + 9·(160·160 + 160·80) ≈ 0.43 M, the projection 0.3 M,
        // the approximate student, decoder and auxiliary decoders ≈ 0.65 M.
        assert!((4_000_000..6_500_000).contains(&params), "{params} parameters");
    }

    #[test]
    fn quick_preset_is_the_same_family_scaled_down() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/quick.toml");
        let table: toml::Table = std::fs::read_to_string(path).unwrap().parse().unwrap();
        let cfg: StudentConfig = table["student"].clone().try_into().unwrap();
        cfg.validate().unwrap();
        let (out, params) = shapes(&cfg, 48, 64);
        assert_eq!(out, [vec![2, 64], vec![2, 4], vec![2, 64], vec![2, 24], vec![2, 10]]);
        let (_, paper) = shapes(&StudentConfig::default(), 48, 64);
        // Width 0.75, depth 0.34 and 5 of B0's 7 stages: 0.77 M against the paper's 5.0 M parameters.
        assert!(params * 6 < paper, "quick {params} vs paper {paper} parameters");
        assert_eq!(cfg.stage_specs().iter().map(|s| s.3).collect::<Vec<_>>(), [16, 24, 32, 64, 88]);
        let blocks = cfg.blocks();
        let grus: Vec<(&str, &str)> =
            blocks.iter().filter_map(|b| Some((b.name.as_str(), b.gru.as_deref()?))).collect();
        assert_eq!(grus, [("s3b0", "gru3"), ("s4b1", "gru4")], "one ConvGRU after the last block of stages 3 and 4");
        assert!(blocks.windows(2).all(|p| p[0].c_out == p[1].c_in), "channels chain");
    }

    #[test]
    fn state_inputs_select_the_ablation_observations() {
        assert_eq!(StateInputs::None.obs_indices(), Vec::<usize>::new());
        assert_eq!(StateInputs::NoVelocities.obs_indices().len(), 10);
        assert_eq!(StateInputs::NoLinearVelocity.obs_indices().len(), 13);
        assert_eq!(StateInputs::Full.obs_indices().len(), 16);
        assert!(!StateInputs::NoAngularVelocity.obs_indices().contains(&evpilot_sim::observation::OMEGA_BODY));
    }
}
