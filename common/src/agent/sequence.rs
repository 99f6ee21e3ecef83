//! Running a recurrent cell ([`Cell`]: the paper's LSTM, a GRU or minGRU)
//! over `[T, B]` rollout sequences whose episodes start anywhere inside
//! them, exactly: the state is zeroed before every episode start and taken
//! from the chunk's stored initial state otherwise.
//!
//! The LSTM and the GRU are torch's fused cells, run by the methods below;
//! minGRU's gates do not read the state, so its products run once over the
//! whole sequence and only an elementwise recurrence steps through time.
//!
//! Five exact ways for the fused cells, selectable for measurement
//! ([`SequenceMethod`]):
//! - `StepLoop`: one fused LSTM call per time step, the state multiplied by a
//!   keep-mask before each (what the rollout does);
//! - `Packed`: the sequences cut at episode starts into segments, sorted by
//!   length and packed (`lstm.data` with batch sizes) — every valid step
//!   computed once, no padding;
//! - `Padded`: the same segments padded to the longest and run through the
//!   fused LSTM in one call; padding outputs are never read back;
//! - `Bucketed`: the segments grouped by length into buckets, each padded to
//!   a shape from a small set and run in one fused call: the grouping that
//!   costs least, a call weighed against its padding ([`plan_buckets`]).
//!   Since the shapes recur from update to update, a long run asks oneDNN
//!   for the same few kernels and workspace sizes at every update, not new
//!   ones each time (which would grow the heap without bound).
//! - `Chunked`: the sorted segments run side by side, cut in time into
//!   chunks ([`plan_chunks`]): a chunk is one fused call over the segments
//!   still running at its first step, from the states the previous chunk
//!   ended with. Every step of every segment is one row of one call; the
//!   padding is only the ends of the segments that stop inside a chunk, and
//!   the calls run as many steps one after the other as the longest segment
//!   has (the buckets run their lengths' sum), each step on more rows.
//!   Shapes from the same small set as the buckets'. Not the default: the
//!   LSTM-256 fast preset learned worse with it
//!   (docs/results/fast/NOTES.md, "Chunks against buckets on the fast
//!   preset"), for a reason not found yet — its bf16 error is the buckets'
//!   (tests/tests/it/recurrent.rs, `chunks_in_bf16_err_no_more_than_buckets`).
//!
//! All five return outputs `[T, B, H]` in the input's order; the step loop
//! and the packed run also return the state after the last step.

use std::ops::Range;

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// How recurrent sequences are run in training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SequenceMethod {
    /// One LSTM call per step with a keep-mask.
    StepLoop,
    /// Segments cut at episode starts, packed by length.
    Packed,
    /// Segments cut at episode starts, padded to the longest.
    Padded,
    /// Segments cut at episode starts, grouped by length into buckets, each
    /// padded to its longest (the training default, `ppo.sequence`).
    #[default]
    Bucketed,
    /// Segments cut at episode starts, sorted by length, run in time chunks
    /// over the segments still running, the state carried from chunk to
    /// chunk.
    Chunked,
}

/// Segments of `[T, B]` sequences cut at episode starts, sorted by length
/// (longest first, ties by position), as index plans.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SegmentPlan {
    /// `(env, first step, length, continues the chunk's initial state)` per segment, sorted.
    pub segments: Vec<(usize, usize, usize, bool)>,
    /// Longest segment.
    pub max_len: usize,
    /// Packed order: flat index `t * B + b` of each packed element.
    pub pack: Vec<i64>,
    /// `batch_sizes[l]`: segments longer than l.
    pub batch_sizes: Vec<i64>,
    /// For each env, the sorted index of its last segment.
    pub last_segment: Vec<usize>,
}

impl SegmentPlan {
    /// The plan for `starts` (`[T, B]` row-major).
    pub fn new(starts: &[bool], t_len: usize, b: usize) -> SegmentPlan {
        assert_eq!(starts.len(), t_len * b);
        let mut segments = Vec::new();
        for env in 0..b {
            let mut first = 0;
            for t in 1..=t_len {
                if t == t_len || starts[t * b + env] {
                    segments.push((env, first, t - first, !starts[first * b + env]));
                    first = t;
                }
            }
        }
        // Longest first; the sort is stable, so ties keep (env, first) order.
        segments.sort_by_key(|s| std::cmp::Reverse(s.2));
        let max_len = segments.first().map_or(0, |s| s.2);
        let mut pack = Vec::with_capacity(t_len * b);
        let mut batch_sizes = Vec::with_capacity(max_len);
        for l in 0..max_len {
            let active = segments.iter().take_while(|s| s.2 > l).count();
            batch_sizes.push(active as i64);
            pack.extend(
                segments[..active]
                    .iter()
                    .map(|&(env, first, _, _)| ((first + l) * b + env) as i64),
            );
        }
        let mut last_segment = vec![0; b];
        let mut last_first = vec![0; b];
        for (k, &(env, first, _, _)) in segments.iter().enumerate() {
            if first >= last_first[env] {
                last_first[env] = first;
                last_segment[env] = k;
            }
        }
        SegmentPlan {
            segments,
            max_len,
            pack,
            batch_sizes,
            last_segment,
        }
    }

    /// The inverse of `pack`: for each flat index, its packed position.
    pub fn unpack(&self) -> Vec<i64> {
        let mut inv = vec![0i64; self.pack.len()];
        for (pos, &flat) in self.pack.iter().enumerate() {
            inv[flat as usize] = pos as i64;
        }
        inv
    }
}

/// The recurrent cell of a network (`policy.cell`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Cell {
    /// The paper's LSTM: state (h, c), four gates, `4H × (in + H)` weights.
    #[default]
    Lstm,
    /// PyTorch's GRU: state h, three gates, `3H × (in + H)` weights.
    Gru,
    /// minGRU (Feng et al. 2024, "Were RNNs all we needed?"): the gate and
    /// the candidate read the input only, `z = σ(W_z x)`, `h̃ = W_h x`,
    /// `h = (1 − z) ⊙ h_prev + z ⊙ h̃`, so every product is one matrix
    /// product over the whole sequence and the recurrence is elementwise;
    /// `2H × in` weights.
    MinGru,
}

impl Cell {
    /// Every cell, in the order the config lists them.
    pub const ALL: [Cell; 3] = [Cell::Lstm, Cell::Gru, Cell::MinGru];

    /// The config's name of the cell.
    pub fn name(self) -> &'static str {
        match self {
            Cell::Lstm => "lstm",
            Cell::Gru => "gru",
            Cell::MinGru => "min-gru",
        }
    }

    /// Gate rows per hidden unit: the height of the weights is this × H.
    pub fn gates(self) -> i64 {
        match self {
            Cell::Lstm => 4,
            Cell::Gru => 3,
            Cell::MinGru => 2,
        }
    }

    /// Whether the state has a cell part `c` besides `h` (the LSTM's); the
    /// other cells carry a `c` of zeros through untouched, so every state
    /// has the same two parts whatever the cell.
    pub fn has_c(self) -> bool {
        self == Cell::Lstm
    }

    /// Whether the gates read the previous state (the fused cells), so the
    /// sequence methods apply; minGRU's do not and it runs its own loop.
    pub fn reads_state(self) -> bool {
        self != Cell::MinGru
    }
}

/// One fused multi-step call of `cell` (LSTM or GRU) over `x [L, R, in]`
/// from `(h, c)` (`[1, R, H]`): the outputs `[L, R, H]` and the final
/// state; a GRU passes `c` through.
fn fused(
    cell: Cell,
    x: &Tensor,
    h: &Tensor,
    c: &Tensor,
    params: &[&Tensor],
) -> (Tensor, Tensor, Tensor) {
    match cell {
        Cell::Lstm => x.lstm(&[h, c], params, true, 1, 0.0, true, false, false),
        Cell::Gru => {
            let (out, hy) = x.gru(h, params, true, 1, 0.0, true, false, false);
            (out, hy, c.shallow_clone())
        }
        Cell::MinGru => unreachable!("minGRU runs its own loop"),
    }
}

/// minGRU over `z [T, B, in]` from `h0 [1, B, H]`, the state zeroed before
/// each step where `starts` is set; `params` are `[weight_ih (2H × in),
/// bias_ih (2H)]`, the gate's rows first. Returns the outputs `[T, B, H]`
/// and the final `h`. Both products run once over all `T × B` rows; only
/// the elementwise recurrence steps through time.
fn min_gru(params: &[&Tensor], z: &Tensor, starts: &[bool], h0: &Tensor) -> (Tensor, Tensor) {
    let size = z.size();
    let (t_len, b) = (size[0], size[1]);
    let hidden = h0.size()[2];
    let gates = z.linear(params[0], Some(params[1]));
    let gate = gates.narrow(2, 0, hidden).sigmoid();
    let candidate = gates.narrow(2, hidden, hidden);
    let keep: Vec<f32> = starts.iter().map(|&s| if s { 0.0 } else { 1.0 }).collect();
    let keep = Tensor::from_slice(&keep)
        .view([t_len, b, 1])
        .to_device(z.device())
        .to_kind(z.kind());
    // h_t = a_t ⊙ h_{t−1} + u_t with a = keep ⊙ (1 − z), u = z ⊙ h̃.
    let decay: Tensor = gate.ones_like().g_sub(&gate) * &keep;
    let update: Tensor = &gate * &candidate;
    let mut h = h0.squeeze_dim(0);
    let mut outs = Vec::with_capacity(t_len as usize);
    for t in 0..t_len {
        h = decay.get(t) * &h + update.get(t);
        outs.push(h.shallow_clone());
    }
    (Tensor::stack(&outs, 0), h.unsqueeze(0))
}

fn state_per_segment(plan: &SegmentPlan, h0: &Tensor, c0: &Tensor) -> (Tensor, Tensor) {
    // Row b of the padded state is zero: segments that start an episode read it.
    let b = h0.size()[1];
    let zero = h0.zeros_like().narrow(1, 0, 1);
    let h_ext = Tensor::cat(&[h0, &zero], 1);
    let c_ext = Tensor::cat(&[c0, &zero], 1);
    let idx: Vec<i64> = plan
        .segments
        .iter()
        .map(|&(env, _, _, cont)| if cont { env as i64 } else { b })
        .collect();
    let idx = Tensor::from_slice(&idx).to_device(h0.device());
    (h_ext.index_select(1, &idx), c_ext.index_select(1, &idx))
}

fn final_state(plan: &SegmentPlan, h: &Tensor, c: &Tensor) -> (Tensor, Tensor) {
    let idx: Vec<i64> = plan.last_segment.iter().map(|&k| k as i64).collect();
    let idx = Tensor::from_slice(&idx).to_device(h.device());
    (h.index_select(1, &idx), c.index_select(1, &idx))
}

/// Runs `cell` over `z [T, B, in]` from `(h0, c0)` (`[1, B, H]`), zeroing
/// the state before each step where `starts` (`[T, B]`, row-major) is set.
/// `params` in aten's order (weight_ih, weight_hh, bias_ih, bias_hh; for
/// minGRU weight_ih, bias_ih). minGRU runs its own loop whatever `method`
/// says, and gives the final state.
pub fn run_cell(
    cell: Cell,
    method: SequenceMethod,
    params: &[Tensor],
    z: &Tensor,
    starts: &[bool],
    h0: &Tensor,
    c0: &Tensor,
) -> (Tensor, Option<(Tensor, Tensor)>) {
    let size = z.size();
    let (t_len, b, input) = (size[0], size[1], size[2]);
    let hidden = h0.size()[2];
    let params: Vec<&Tensor> = params.iter().collect();
    if cell == Cell::MinGru {
        let (out, h) = min_gru(&params, z, starts, h0);
        return (out, Some((h, c0.shallow_clone())));
    }
    match method {
        SequenceMethod::StepLoop => {
            let keep: Vec<f32> = starts.iter().map(|&s| if s { 0.0 } else { 1.0 }).collect();
            let keep = Tensor::from_slice(&keep)
                .view([t_len, b])
                .to_device(z.device())
                .to_kind(z.kind());
            let (mut h, mut c) = (h0.shallow_clone(), c0.shallow_clone());
            let mut outs = Vec::with_capacity(t_len as usize);
            for t in 0..t_len {
                let k = keep.get(t).view([1, b, 1]);
                h = &h * &k;
                c = &c * &k;
                let (out, h2, c2) = fused(cell, &z.get(t).unsqueeze(0), &h, &c, &params);
                outs.push(out.squeeze_dim(0));
                (h, c) = (h2, c2);
            }
            (Tensor::stack(&outs, 0), Some((h, c)))
        }
        SequenceMethod::Packed => {
            let plan = SegmentPlan::new(starts, t_len as usize, b as usize);
            let flat = z.reshape([t_len * b, input]);
            let data = flat.index_select(0, &Tensor::from_slice(&plan.pack).to_device(z.device()));
            let (hs, cs) = state_per_segment(&plan, h0, c0);
            let batch_sizes = Tensor::from_slice(&plan.batch_sizes);
            let (out, h, c) = match cell {
                Cell::Gru => {
                    let (out, h) = Tensor::gru_data(
                        &data,
                        &batch_sizes,
                        &hs,
                        &params,
                        true,
                        1,
                        0.0,
                        true,
                        false,
                    );
                    (out, h, cs)
                }
                _ => Tensor::lstm_data(
                    &data,
                    &batch_sizes,
                    &[&hs, &cs],
                    &params,
                    true,
                    1,
                    0.0,
                    true,
                    false,
                ),
            };
            let unpack = Tensor::from_slice(&plan.unpack()).to_device(z.device());
            let out = out.index_select(0, &unpack).view([t_len, b, hidden]);
            (out, Some(final_state(&plan, &h, &c)))
        }
        SequenceMethod::Padded => (
            padded_buckets(cell, &params, z, starts, h0, c0, Buckets::One),
            None,
        ),
        SequenceMethod::Bucketed => (
            padded_buckets(cell, &params, z, starts, h0, c0, Buckets::LeastCost),
            None,
        ),
        SequenceMethod::Chunked => (chunked(cell, &params, z, starts, h0, c0), None),
    }
}

/// `x` rounded up to a coarse grid: multiples of `min_step` first, then
/// four values per octave (past `8 × min_step`, less than a quarter more).
pub fn coarse(x: usize, min_step: usize) -> usize {
    x.next_multiple_of((x.next_power_of_two() / 8).max(min_step))
}

/// The padded length of a bucket whose longest segment is `len` steps, in a
/// rollout of `t_len`: exact up to 8, then 10, 12, 14, 16, 20, 24, … (at
/// most `t_len`).
pub fn bucket_length(len: usize, t_len: usize) -> usize {
    coarse(len, 1).min(t_len)
}

/// The padded row count of a bucket of `segments` segments: 8, 16, …, 64,
/// 80, 96, 112, 128, 160, …
pub fn bucket_rows(segments: usize) -> usize {
    coarse(segments, 8)
}

/// What one fused LSTM call (forward and backward) costs beyond its
/// steps, in row-steps, for [`plan_buckets`]: a call's fixed cost, weighed
/// against its padding (`cargo bench -p dialnav-learner --bench lstm_call`
/// times a call). The buckets of costs from 50 to 400 run alike, so the
/// value is not critical (`DIALNAV_BENCH_CALL_COSTS` of the `update_phases`
/// bench compares them; docs/results/update/NOTES.md, "What a call costs").
pub const BUCKET_CALL_COST: usize = 200;

/// What one chunk's call costs beyond its row-steps, in row-steps, for
/// [`plan_chunks`]. The chunks of costs from 50 to 400 run alike (as for
/// [`BUCKET_CALL_COST`]); 100 is the middle of that range
/// (docs/results/update/NOTES.md, "What a call costs").
pub const CHUNK_CALL_COST: usize = 100;

/// A time chunk of the sorted segments: steps `start..start + len` (padded
/// to `len`) of the first `segments` of them, the ones longer than
/// `start`, padded to `rows`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Chunk {
    /// First step.
    pub start: usize,
    /// Steps, from [`bucket_length`]'s set.
    pub len: usize,
    /// Segments running at `start`: the first ones in sorted order.
    pub segments: usize,
    /// Padded rows, [`bucket_rows`] of `segments`.
    pub rows: usize,
}

/// The time chunks that cost least (each [`CHUNK_CALL_COST`] plus its padded
/// `len × rows`) for segments whose `running[l]` is the count longer than
/// `l` (the plan's `batch_sizes`, non-increasing, one per step of the
/// longest): a chunk's length from [`bucket_length`]'s set, its rows
/// [`bucket_rows`] of the segments running at its first step. Every chunk but
/// the last ends exactly where the next begins; the last may run past the
/// longest segment. Dynamic programming over the first steps.
pub fn plan_chunks(running: &[i64], t_len: usize) -> Vec<Chunk> {
    plan_chunks_costing(running, t_len, CHUNK_CALL_COST)
}

/// [`plan_chunks`] with a call costing `call_cost` row-steps instead of
/// [`CHUNK_CALL_COST`] (the update bench compares costs with it).
pub fn plan_chunks_costing(running: &[i64], t_len: usize, call_cost: usize) -> Vec<Chunk> {
    let max_len = running.len();
    let mut lengths: Vec<usize> = (1..=t_len).map(|l| bucket_length(l, t_len)).collect();
    lengths.dedup();
    // cost[t]: the least cost of the steps before t; last[t]: its last chunk.
    // Lengths include 1, so every t is reached from every earlier one.
    let mut cost = vec![usize::MAX; max_len + 1];
    let mut last: Vec<Option<Chunk>> = vec![None; max_len + 1];
    cost[0] = 0;
    for start in 0..max_len {
        let segments = running[start] as usize;
        let rows = bucket_rows(segments);
        for &len in &lengths {
            let end = (start + len).min(max_len);
            let c = cost[start] + call_cost + len * rows;
            if c < cost[end] {
                cost[end] = c;
                last[end] = Some(Chunk {
                    start,
                    len,
                    segments,
                    rows,
                });
            }
        }
    }
    let mut chunks = Vec::new();
    let mut t = max_len;
    while let Some(chunk) = last[t].filter(|_| t > 0) {
        chunks.push(chunk);
        t = chunk.start;
    }
    chunks.reverse();
    chunks
}

/// A bucket: sorted segments `start..end`, padded to `len` steps × `rows`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bucket {
    /// First sorted segment.
    pub start: usize,
    /// One past the last.
    pub end: usize,
    /// Padded length.
    pub len: usize,
    /// Padded rows.
    pub rows: usize,
}

/// The buckets for segment lengths sorted longest first that cost least
/// (each [`BUCKET_CALL_COST`] plus its padded `len × rows`), their shapes
/// from [`bucket_length`] and [`bucket_rows`]; segments of one length stay
/// in one bucket. Dynamic programming over the distinct lengths.
pub fn plan_buckets(sorted_lengths: &[usize], t_len: usize) -> Vec<Bucket> {
    plan_buckets_costing(sorted_lengths, t_len, BUCKET_CALL_COST)
}

/// [`plan_buckets`] with a call costing `call_cost` row-steps instead of
/// [`BUCKET_CALL_COST`] (the update bench compares costs with it).
pub fn plan_buckets_costing(
    sorted_lengths: &[usize],
    t_len: usize,
    call_cost: usize,
) -> Vec<Bucket> {
    // Where a new length begins, and the end.
    let mut cuts: Vec<usize> = (0..sorted_lengths.len())
        .filter(|&i| i == 0 || sorted_lengths[i] != sorted_lengths[i - 1])
        .collect();
    cuts.push(sorted_lengths.len());
    let shape = |i: usize, j: usize| {
        let (start, end) = (cuts[i], cuts[j]);
        Bucket {
            start,
            end,
            len: bucket_length(sorted_lengths[start], t_len),
            rows: bucket_rows(end - start),
        }
    };
    // best[j]: (least cost of the segments before cut j, the cut its last bucket starts at).
    let mut best = vec![(0usize, 0usize); cuts.len()];
    for j in 1..cuts.len() {
        best[j] = (0..j)
            .map(|i| {
                let b = shape(i, j);
                (best[i].0 + call_cost + b.len * b.rows, i)
            })
            .min()
            .expect("j > 0");
    }
    let mut buckets = Vec::new();
    let mut j = cuts.len() - 1;
    while j > 0 {
        let i = best[j].1;
        buckets.push(shape(i, j));
        j = i;
    }
    buckets.reverse();
    buckets
}

/// How [`padded_buckets`] groups the segments.
#[derive(Clone, Copy)]
enum Buckets {
    /// One bucket, padded to the longest segment.
    One,
    /// The least-cost buckets of [`plan_buckets`], shapes from a small set.
    LeastCost,
}

/// Segments sorted by length, grouped into buckets, each bucket padded and
/// run through the fused LSTM in one call; the outputs are gathered back to
/// `[T, B, H]`. Padding steps read a zero input row, padding rows start from
/// a zero state, and their outputs are never read, so the result is exact.
///
/// With [`Buckets::LeastCost`] every bucket's shape comes from a small set that
/// recurs from update to update, so a long run asks oneDNN for the same few
/// shapes (kernels and workspaces) instead of new ones at every update.
fn padded_buckets(
    cell: Cell,
    params: &[&Tensor],
    z: &Tensor,
    starts: &[bool],
    h0: &Tensor,
    c0: &Tensor,
    buckets: Buckets,
) -> Tensor {
    let mut calls = PaddedCalls::new(z, starts, h0);
    let plan = &calls.plan;
    let (hs, cs) = state_per_segment(plan, h0, c0);
    let buckets = match buckets {
        Buckets::One => vec![Bucket {
            start: 0,
            end: plan.segments.len(),
            len: plan.max_len,
            rows: plan.segments.len(),
        }],
        Buckets::LeastCost => {
            let lengths: Vec<usize> = plan.segments.iter().map(|s| s.2).collect();
            plan_buckets(&lengths, calls.t_len)
        }
    };
    for bucket in buckets {
        let segments = bucket.start..bucket.end;
        let x = calls.input(segments.clone(), 0, bucket.len, bucket.rows);
        let (h, c) = (
            padded_state(&hs, segments.clone(), bucket.rows),
            padded_state(&cs, segments, bucket.rows),
        );
        let (out, _, _) = fused(cell, &x, &h, &c, params);
        calls.output(&out);
    }
    calls.gather_back()
}

/// Segments sorted by length, run side by side in the time chunks of
/// [`plan_chunks`]: each chunk one fused call over the segments still
/// running at its first step, from the state the previous chunk ended with
/// (the first from each segment's initial state); the outputs are gathered
/// back to `[T, B, H]`. A segment that ends inside a chunk reads zero input
/// rows for the rest of it and its later outputs are never read; padding
/// rows start from a zero state; so the result is exact, and the gradients
/// flow from chunk to chunk through the carried state.
fn chunked(
    cell: Cell,
    params: &[&Tensor],
    z: &Tensor,
    starts: &[bool],
    h0: &Tensor,
    c0: &Tensor,
) -> Tensor {
    let mut calls = PaddedCalls::new(z, starts, h0);
    let (mut h, mut c) = state_per_segment(&calls.plan, h0, c0);
    for chunk in plan_chunks(&calls.plan.batch_sizes, calls.t_len) {
        let segments = 0..chunk.segments;
        let x = calls.input(segments.clone(), chunk.start, chunk.len, chunk.rows);
        let (hx, cx) = (
            padded_state(&h, segments.clone(), chunk.rows),
            padded_state(&c, segments, chunk.rows),
        );
        let (out, hy, cy) = fused(cell, &x, &hx, &cx, params);
        calls.output(&out);
        (h, c) = (hy, cy);
    }
    calls.gather_back()
}

/// The padded fused calls of [`padded_buckets`] and [`chunked`]: each
/// call's input gathered from the sorted segments, and every call's outputs
/// gathered back to `[T, B, H]` in the input's order.
struct PaddedCalls {
    plan: SegmentPlan,
    t_len: usize,
    b: usize,
    hidden: i64,
    /// `z` as `[T·B + 1, in]`: its rows, then the zero row that padding reads.
    flat: Tensor,
    /// For each flat index `t·B + b`, its row in the calls' outputs, concatenated.
    back: Vec<i64>,
    outputs: Vec<Tensor>,
    /// Rows of the calls so far.
    offset: i64,
}

impl PaddedCalls {
    fn new(z: &Tensor, starts: &[bool], h0: &Tensor) -> PaddedCalls {
        let size = z.size();
        let (t_len, b, input) = (size[0], size[1], size[2]);
        let n = t_len * b;
        let flat = Tensor::cat(
            &[
                z.reshape([n, input]),
                Tensor::zeros([1, input], (z.kind(), z.device())),
            ],
            0,
        );
        PaddedCalls {
            plan: SegmentPlan::new(starts, t_len as usize, b as usize),
            t_len: t_len as usize,
            b: b as usize,
            hidden: h0.size()[2],
            flat,
            back: vec![0; n as usize],
            outputs: Vec::new(),
            offset: 0,
        }
    }

    /// The input `[len, rows, in]` of a call over the sorted `segments`,
    /// their steps `first..first + len` (a step past a segment's end, and a
    /// padding row, read the zero row); records where its outputs go.
    fn input(&mut self, segments: Range<usize>, first: usize, len: usize, rows: usize) -> Tensor {
        let n = (self.t_len * self.b) as i64;
        let (l, count) = (len as i64, rows as i64);
        let mut gather = vec![n; (l * count) as usize];
        for (k, &(env, start, seg_len, _)) in self.plan.segments[segments].iter().enumerate() {
            for step in first..(first + len).min(seg_len) {
                let flat_index = ((start + step) * self.b + env) as i64;
                let pos = (step - first) as i64 * count + k as i64;
                gather[pos as usize] = flat_index;
                self.back[flat_index as usize] = self.offset + pos;
            }
        }
        self.flat
            .index_select(
                0,
                &Tensor::from_slice(&gather).to_device(self.flat.device()),
            )
            .view([l, count, -1])
    }

    /// A call's output `[len, rows, H]`, in the order of its input.
    fn output(&mut self, out: &Tensor) {
        let flat = out.reshape([-1, self.hidden]);
        self.offset += flat.size()[0];
        self.outputs.push(flat);
    }

    /// Every step's output, `[T, B, H]`.
    fn gather_back(self) -> Tensor {
        let device = self.flat.device();
        Tensor::cat(&self.outputs, 0)
            .index_select(0, &Tensor::from_slice(&self.back).to_device(device))
            .view([self.t_len as i64, self.b as i64, self.hidden])
    }
}

/// The state `[1, rows, H]` of a call over the sorted `segments`: their rows
/// of `state` (`[1, S, H]`, per sorted segment), then zero rows to `rows`.
fn padded_state(state: &Tensor, segments: Range<usize>, rows: usize) -> Tensor {
    let held = state.narrow(1, segments.start as i64, segments.len() as i64);
    if rows == segments.len() {
        return held;
    }
    let hidden = state.size()[2];
    let zeros = Tensor::zeros(
        [1, (rows - segments.len()) as i64, hidden],
        (state.kind(), state.device()),
    );
    Tensor::cat(&[held, zeros], 1)
}

/// A `[T, B]` row-major boolean slice from a float tensor of 0/1.
pub fn starts_from_tensor(starts: &Tensor) -> Vec<bool> {
    let v: Vec<f32> = Vec::try_from(
        starts
            .to_device(Device::Cpu)
            .to_kind(Kind::Float)
            .flatten(0, -1),
    )
    .expect("f32 starts");
    v.into_iter().map(|x| x != 0.0).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_plan_by_hand() {
        // T = 4, B = 2. env 0 starts at t = 2; env 1 at t = 0 and t = 1.
        let starts = [false, true, false, true, true, false, false, false];
        let plan = SegmentPlan::new(&starts, 4, 2);
        // Segments: env0 [0,2) cont, env0 [2,4) new, env1 [0,1) new, env1 [1,4) new.
        assert_eq!(
            plan.segments,
            vec![
                (1, 1, 3, false),
                (0, 0, 2, true),
                (0, 2, 2, false),
                (1, 0, 1, false)
            ]
        );
        assert_eq!(plan.max_len, 3);
        assert_eq!(plan.batch_sizes, vec![4, 3, 1]);
        // l = 0: (t1,e1)=3, (t0,e0)=0, (t2,e0)=4, (t0,e1)=1; l = 1: 5, 2, 6; l = 2: 7.
        assert_eq!(plan.pack, vec![3, 0, 4, 1, 5, 2, 6, 7]);
        assert_eq!(plan.last_segment, vec![2, 0]);
        let inv = plan.unpack();
        for (pos, &flat) in plan.pack.iter().enumerate() {
            assert_eq!(inv[flat as usize], pos as i64);
        }
    }

    fn params(input: i64, hidden: i64) -> Vec<Tensor> {
        cell_params(Cell::Lstm, input, hidden)
    }

    fn cell_params(cell: Cell, input: i64, hidden: i64) -> Vec<Tensor> {
        let k = 1.0 / (hidden as f64).sqrt();
        let u = |s: &[i64]| (Tensor::rand(s, (Kind::Float, Device::Cpu)) * 2.0 - 1.0) * k;
        let g = cell.gates() * hidden;
        match cell {
            Cell::MinGru => vec![u(&[g, input]), u(&[g])],
            _ => vec![u(&[g, input]), u(&[g, hidden]), u(&[g]), u(&[g])],
        }
    }

    /// Leaves that take gradients, copies of `p`.
    fn leaves(p: &[Tensor]) -> Vec<Tensor> {
        p.iter()
            .map(|x| x.detach().set_requires_grad(true))
            .collect()
    }

    #[test]
    fn bucket_shapes_come_from_a_coarse_grid() {
        let lengths: Vec<usize> = (1..=20).map(|l| bucket_length(l, 128)).collect();
        assert_eq!(
            lengths,
            [
                1, 2, 3, 4, 5, 6, 7, 8, 10, 10, 12, 12, 14, 14, 16, 16, 20, 20, 20, 20
            ]
        );
        assert_eq!(bucket_length(65, 128), 80);
        assert_eq!(bucket_length(113, 128), 128);
        assert_eq!(bucket_length(97, 100), 100, "never past the rollout");
        let rows: Vec<usize> = [1, 8, 9, 64, 65, 81, 129, 4000]
            .iter()
            .map(|&r| bucket_rows(r))
            .collect();
        assert_eq!(rows, [8, 8, 16, 64, 80, 96, 160, 4096]);
        // Up to 4,096 rows and 128 steps, 32 row counts and 24 lengths.
        let mut r: Vec<usize> = (1..=4096).map(bucket_rows).collect();
        r.dedup();
        let mut l: Vec<usize> = (1..=128).map(|x| bucket_length(x, 128)).collect();
        l.dedup();
        assert_eq!((r.len(), l.len()), (32, 24));
    }

    #[test]
    fn plan_buckets_splits_and_merges_by_cost() {
        let b = |start, end, len, rows| Bucket {
            start,
            end,
            len,
            rows,
        };
        // 8 × 64 steps and 8 × 1: one bucket costs 200 + 64·16 = 1224, two
        // cost 200 + 64·8 + 200 + 1·8 = 920.
        let mut lengths = vec![64; 8];
        lengths.extend([1; 8]);
        assert_eq!(
            plan_buckets(&lengths, 128),
            [b(0, 8, 64, 8), b(8, 16, 1, 8)]
        );
        // 8 × 3 and 8 × 2: one bucket 200 + 3·16 = 248 against 440.
        let lengths = [3, 3, 3, 3, 3, 3, 3, 3, 2, 2, 2, 2, 2, 2, 2, 2];
        assert_eq!(plan_buckets(&lengths, 128), [b(0, 16, 3, 16)]);
        // Lengths 9 round up to 10; 3 segments take 8 rows.
        assert_eq!(plan_buckets(&[9, 9, 9], 128), [b(0, 3, 10, 8)]);
        assert!(plan_buckets(&[], 128).is_empty());
    }

    #[test]
    fn plan_chunks_by_hand() {
        let c = |start, len, segments, rows| Chunk {
            start,
            len,
            segments,
            rows,
        };
        // 8 segments of 64 steps and 8 of 1: one chunk of 64 steps over 16
        // rows costs 100 + 64·16 = 1124; a chunk of 1 step over 16 rows, then
        // one of 64 over the 8 still running, 100 + 16 + 100 + 64·8 = 728
        // (the second padded to 64, past the longest).
        let mut running = vec![8i64; 64];
        running[0] = 16;
        assert_eq!(
            plan_chunks(&running, 128),
            [c(0, 1, 16, 16), c(1, 64, 8, 8)]
        );
        // Few steps: one chunk, the length rounded up on the grid (9 → 10).
        assert_eq!(plan_chunks(&[3; 9], 128), [c(0, 10, 3, 8)]);
        assert!(plan_chunks(&[], 128).is_empty());
        // Every chunk but the last ends where the next begins, over the
        // segments running there.
        let running: Vec<i64> = (0..50).map(|l| 300 - 6 * l).collect();
        let chunks = plan_chunks(&running, 128);
        assert!(chunks.len() > 2, "{chunks:?}");
        assert_eq!(chunks[0].start, 0);
        for pair in chunks.windows(2) {
            assert_eq!(pair[0].start + pair[0].len, pair[1].start);
            assert_eq!(pair[1].segments, running[pair[1].start] as usize);
        }
        let last = chunks.last().unwrap();
        assert!(last.start + last.len >= 50);
    }

    /// Many short episodes in many environments: the chunked run cuts time
    /// into several chunks, the state carried between them, and agrees with
    /// the step loop in outputs and gradients.
    #[test]
    fn chunks_carry_the_state_exactly() {
        tch::manual_seed(6);
        let (t, b, input, hidden) = (40, 48, 5, 4);
        let starts: Vec<bool> = (0..t * b).map(|i| (i * 2_654_435_761) % 11 == 0).collect();
        let plan = SegmentPlan::new(&starts, t, b);
        let chunks = plan_chunks(&plan.batch_sizes, t);
        assert!(chunks.len() >= 3, "several chunks: {chunks:?}");
        let z = Tensor::randn([t as i64, b as i64, input], (Kind::Float, Device::Cpu));
        let h0 = Tensor::randn([1, b as i64, hidden], (Kind::Float, Device::Cpu));
        let c0 = Tensor::randn([1, b as i64, hidden], (Kind::Float, Device::Cpu));
        let p = params(input, hidden);
        let run = |method| {
            let leaf = leaves(&p);
            let (out, _) = run_cell(Cell::Lstm, method, &leaf, &z, &starts, &h0, &c0);
            (&out * &out).sum(Kind::Float).backward();
            (out.detach(), leaf[1].grad(), leaf[0].grad())
        };
        let (o, g_hh, g_ih) = run(SequenceMethod::StepLoop);
        let (o2, g_hh2, g_ih2) = run(SequenceMethod::Chunked);
        assert!(o.allclose(&o2, 1e-5, 1e-6, false), "outputs");
        assert!(
            g_hh.allclose(&g_hh2, 1e-4, 1e-5, false),
            "hidden weight gradients"
        );
        assert!(
            g_ih.allclose(&g_ih2, 1e-4, 1e-5, false),
            "input weight gradients"
        );
    }

    #[test]
    fn the_five_methods_agree_on_outputs_state_and_gradients() {
        for cell in [Cell::Lstm, Cell::Gru] {
            tch::manual_seed(5);
            let (t, b, input, hidden) = (12, 5, 7, 6);
            let mut starts = vec![false; t * b];
            for (i, s) in starts.iter_mut().enumerate() {
                *s = (i * 7919) % 5 == 0 || i < b && i % 2 == 0;
            }
            let z = Tensor::randn([t as i64, b as i64, input], (Kind::Float, Device::Cpu));
            let h0 = Tensor::randn([1, b as i64, hidden], (Kind::Float, Device::Cpu));
            // A GRU has no cell state: its c is the zeros it starts from.
            let c0 = match cell {
                Cell::Lstm => Tensor::randn([1, b as i64, hidden], (Kind::Float, Device::Cpu)),
                _ => Tensor::zeros([1, b as i64, hidden], (Kind::Float, Device::Cpu)),
            };
            let p = cell_params(cell, input, hidden);
            let mut results = Vec::new();
            for method in [
                SequenceMethod::StepLoop,
                SequenceMethod::Packed,
                SequenceMethod::Padded,
                SequenceMethod::Bucketed,
                SequenceMethod::Chunked,
            ] {
                let leaf = leaves(&p);
                let zl = z.detach().set_requires_grad(true);
                let (out, state) = run_cell(cell, method, &leaf, &zl, &starts, &h0, &c0);
                (&out * &out).sum(Kind::Float).backward();
                let state = state.map(|(h, c)| (h.detach(), c.detach()));
                results.push((out.detach(), state, leaf[1].grad(), zl.grad()));
            }
            let (o, state, g, gz) = &results[0];
            let (h, c) = state.as_ref().unwrap();
            if cell == Cell::Gru {
                assert!(c.equal(&c0), "{cell:?}: c stays zero");
            }
            for (i, (o2, state2, g2, gz2)) in results.iter().enumerate().skip(1) {
                assert!(
                    o.allclose(o2, 1e-5, 1e-6, false),
                    "{cell:?}: outputs differ for method {i}"
                );
                if let Some((h2, c2)) = state2 {
                    assert!(
                        h.allclose(h2, 1e-5, 1e-6, false) && c.allclose(c2, 1e-5, 1e-6, false),
                        "{cell:?}: state {i}"
                    );
                }
                assert!(
                    g.allclose(g2, 1e-4, 1e-5, false),
                    "{cell:?}: weight gradients differ for method {i}"
                );
                assert!(
                    gz.allclose(gz2, 1e-4, 1e-5, false),
                    "{cell:?}: input gradients differ for method {i}"
                );
            }
        }
    }

    /// minGRU against its definition written out step by step: outputs,
    /// the final state, the state zeroed at episode starts, and every
    /// method giving the same (it runs one loop whatever the method).
    #[test]
    fn min_gru_is_its_definition() {
        tch::manual_seed(7);
        let (t, b, input, hidden) = (9, 3, 4, 5);
        let starts: Vec<bool> = (0..t * b).map(|i| i % 7 == 2).collect();
        let z = Tensor::randn([t as i64, b as i64, input], (Kind::Float, Device::Cpu));
        let h0 = Tensor::randn([1, b as i64, hidden], (Kind::Float, Device::Cpu));
        let c0 = Tensor::zeros([1, b as i64, hidden], (Kind::Float, Device::Cpu));
        let p = cell_params(Cell::MinGru, input, hidden);
        let (out, state) = run_cell(
            Cell::MinGru,
            SequenceMethod::Bucketed,
            &p,
            &z,
            &starts,
            &h0,
            &c0,
        );
        let (h_last, c_last) = state.expect("minGRU gives the final state");
        assert!(c_last.equal(&c0));
        let w: Vec<Vec<f32>> = Vec::try_from(&p[0]).unwrap();
        let bias: Vec<f32> = Vec::try_from(&p[1]).unwrap();
        let zs: Vec<Vec<Vec<f32>>> = Vec::try_from(&z).unwrap();
        let mut h: Vec<Vec<f32>> = Vec::<Vec<Vec<f32>>>::try_from(&h0).unwrap().remove(0);
        let outs: Vec<Vec<Vec<f32>>> = Vec::try_from(&out).unwrap();
        for step in 0..t {
            for env in 0..b {
                if starts[step * b + env] {
                    h[env].iter_mut().for_each(|x| *x = 0.0);
                }
                let x = &zs[step][env];
                let row = |r: usize| bias[r] + w[r].iter().zip(x).map(|(a, v)| a * v).sum::<f32>();
                for k in 0..hidden as usize {
                    let gate = 1.0 / (1.0 + (-row(k)).exp());
                    let candidate = row(hidden as usize + k);
                    h[env][k] = (1.0 - gate) * h[env][k] + gate * candidate;
                    let got = outs[step][env][k];
                    assert!(
                        (got - h[env][k]).abs() < 1e-5,
                        "t={step} b={env} k={k}: {got} vs {}",
                        h[env][k]
                    );
                }
            }
        }
        let last: Vec<Vec<f32>> = Vec::<Vec<Vec<f32>>>::try_from(&h_last).unwrap().remove(0);
        for env in 0..b {
            for k in 0..hidden as usize {
                assert!((last[env][k] - h[env][k]).abs() < 1e-5);
            }
        }
        for method in [
            SequenceMethod::StepLoop,
            SequenceMethod::Packed,
            SequenceMethod::Chunked,
        ] {
            let (other, _) = run_cell(Cell::MinGru, method, &p, &z, &starts, &h0, &c0);
            assert!(other.equal(&out), "{method:?}");
        }
    }
}
