"""RBT's settings: RBTConfig (`--rbt.*`), with our defaults, and PAPER, the published ones.

The reasons and measurements behind our defaults are in benchmarks/results/rbt-ablations/,
reward-recovery/, speed/ and offline/; the docstrings below point there.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class RBTConfig:
    """RBT hyper-parameters. The defaults are ours, sized for a 2-core CPU; `PAPER` holds the
    published ones. Sources: [P] paper, [C] authors' code, [I] ours."""

    layers: int = 2
    """Causal transformer blocks ([P][C]: 3)."""
    width: int = 64
    """Embedding width, also the q/k width of the bidirectional layer ([P][C]: 256)."""
    heads: int = 2
    """Causal attention heads ([P]: 4, [C]: 1)."""
    mlp_ratio: int = 4
    """MLP inner width / width ([C]: 1024 / 256)."""
    dropout: float = 0.0
    """Embedding, attention and residual dropout ([P][C]: 0.1). Ours is 0: it recovers the
    reward as well at less cost (benchmarks/results/rbt-ablations/)."""
    reward_temperature: float | None = None
    """q·k of the bidirectional layer is divided by this ([P]: sqrt(width); [C]: 1, unscaled);
    None: sqrt(width)."""
    self_bias: float = 10.0
    """Initial value of a learned logit on each step's attention to itself in the bidirectional
    layer (ours; [P][C]: none, i.e. 0). It breaks the layer's flat optimum, where every r̂ of a
    bag is equal (transformer.py; benchmarks/results/rbt-ablations/)."""
    time_embedding: bool = False
    """Add the episode-timestep embedding to the tokens ([P][C]: yes; ours: no). Fixed-length
    bags start at multiples of their length, so the timestep also tells a step's place in its
    bag, and a model that reads it can split a bag's reward by place rather than by what
    happened (benchmarks/results/rbt-ablations/). config.from_saved reads a saved run whose
    spec lacks this field as on."""
    step_inputs: bool = True
    """The reward head also reads step t's standardised s_t, a_t, s_{t+1}, an MLP embedding of
    s_{t+1} and Gymnasium's terminated flag (ours; [P][C]: no; the paper profile has it off):
    r̂(s_t, a_t, s_{t+1}) in the context of the window, as RRD's r̂(s, a, s'). MuJoCo rewards are
    functions of the step's motion, e.g. Hopper's forward velocity (x_{t+1} - x_t) / dt, which
    the causal outputs of step t can only predict through learned dynamics, and the step that
    ends an episode often differs (Hopper withholds its healthy bonus). r̂_t also gets a linear
    skip from step t's own inputs, which the bidirectional attention would mix with other steps'
    (rbt-nobidir and rbt-none keep it beside their MLP head). With `least_squares_readout` they
    let rbt recover rewards that are functions of the step's motion (benchmarks/results/
    reward-recovery/, rbt-ablations/). config.from_saved reads a saved run whose spec lacks
    this field as off."""
    beta: float = 1.0
    """Weight of the next-state loss ([C]: 1; [P]: unspecified)."""
    length_weighted: bool = False
    """Weight each bag's squared error by (mean bag length in the batch) / (its length) (ours;
    [P][C]: unweighted). Errors of independent steps add up, so a bag sum's error variance grows
    with its length and these are the least-squares weights; bags of one length keep weight 1.
    It helps with bags of many lengths, e.g. whole episodes (benchmarks/results/rbt-ablations/)."""
    least_squares_readout: bool = True
    """Set r̂'s last affine map (the value column of the bidirectional layer; rbt-nobidir: the
    MLP head's output layer) to the exact minimum of the bag loss over the bags of the newest
    `readout_steps` live settled steps, given the rest of the network, before the first gradient
    step and after each fit (ours; [P][C]: no; the paper profile has it off). That loss is
    quadratic in the map, a weighted least squares on the bags' summed readout inputs, which
    gradient steps approach slowly when bags are long and the reward varies little within them
    (benchmarks/results/rbt-ablations/ compares the two readouts).
    Gradient steps train the rest with the map frozen, since Adam moves every weight by about lr
    a step however small its gradient, and the solved map multiplies that; see `lr` for the rate
    they need. Each solve is one forward pass over those steps, so `readout_interval` and
    `readout_growth` say when a fit solves again."""
    readout_steps: int | None = 100_000
    """How many of the newest live settled steps that least squares takes (None: all); it costs
    one forward pass over them per fit."""
    readout_ridge: float | None = None
    """Ridge of that least squares, relative to the mean diagonal of its normal matrix; None:
    chosen at each solve from 1e-6 ... 10 by the error on every fifth bag held out (ridge_solve),
    as early in a run the bags can be fewer than the inputs (with `step_inputs`, the attended
    and the skipped ones: several hundred on Hopper)."""
    readout_interval: int = 200
    """Solve again after a fit once this many gradient steps have passed since the last solve,
    or when `readout_growth` says so: in the loop (rounds of `train_steps` = 20) at least every
    10th round; offline fits of 200 steps or more solve after each fit."""
    readout_growth: float = 0.1
    """Also solve again after a fit once the steps that settled since the last solve reach this
    fraction of the steps that solve took: often while the buffer is small and its data shift
    fast (a map solved on the random steps goes stale on the policy's data), rarely later."""
    lr: float = 3e-4
    """Peak learning rate, reached after the linear warm-up ([P]: 1e-4). Under the solved
    readout (`least_squares_readout`) a larger rate is unstable, since the solved map amplifies
    every step of the weights it reads (benchmarks/probe_readout.py;
    benchmarks/results/rbt-ablations/)."""
    weight_decay: float = 1e-4
    """AdamW weight decay on kernels and the timestep table ([P][C]: 1e-4)."""
    warmup_steps: int = 100
    """Linear warm-up from 0 ([P]: 100, [C]: 800)."""
    decay_steps: int | None = None
    """Length of a cosine decay to `end_lr` counted from step 0 (then constant); None keeps the
    peak after warm-up, as the model must keep up with new data."""
    end_lr: float = 1e-5
    """The learning rate the cosine decay of `decay_steps` ends at (unused when it is None)."""
    pack: bool | None = False
    """Lay training windows end to end, several to a row of W steps (ours;
    rlbr.buffer.windows.pack_windows), so that short windows do not leave most of a row as
    padding: with whole-episode bags of episodes much shorter than the longest, a few packed rows
    hold the bags of many (benchmarks/results/rbt-ablations/). False (the default of training runs): windows
    alone. True: `batch_size` packed rows a step. None (the default of rlbr.offline): chosen at
    each fit, packing only when it pays, when windows alone would be less than `PACK_BELOW` real
    steps (buffer.window_fill; episodes much shorter than W, as in logged data of
    20-1000-step episodes with fixed:1000 bags); then a step takes the fewest rows (a power of
    two) that hold about the real steps of `batch_size` windows alone, so it sees as many bags
    at a fraction of the cost (benchmarks/results/offline). Windows of fixed bags in episodes
    longer than W, or of whole episodes of one length, are nearly all real and stay unpacked.
    The windows that relabel, predict and solve the readout are packed by the same rule
    (`tiles`): each window's r̂ is the same, on fewer padded steps."""
    batch_size: int = 16
    """Windows per gradient step, or rows of packed windows with `pack` ([P][C]: 64). A step's cost
    is linear in it; 16 keeps the whole loop on a CPU close to `uniform`'s cost
    (benchmarks/results/speed/)."""
    min_window: int = 100
    """Shortest window, in steps, and the unit W grows by for whole-episode bags ([C]: train 500,
    relabel 100)."""
    max_episode_steps: int = 1000
    """Episode-length cap: the longest window and the timestep table (this + 1 rows)."""
    pretrain_steps: int = 500
    """Gradient steps of the first fit."""
    train_every: int = 1000
    """Env steps between training rounds."""
    train_steps: int = 20
    """Gradient steps per round (one jitted lax.scan): twice the paper's count, on windows of a
    quarter its batch."""
    refresh_steps: int | None = 10_000
    """Live settled steps the rolling refresh relabels per round (None: all of them, as [C]): a
    fixed cost per round at any buffer size; a 100k buffer is swept every 10 rounds, 1M every
    100."""
    relabel_batch: int = 8
    """Windows per forward pass when relabelling and solving the readout. On a CPU small batches
    run faster per window (benchmarks/results/speed/); the paper profile, meant for a GPU, keeps
    64."""
    attention_tile: int = 128
    """Block attention in gradient steps (ours; rlbr.methods.rbt.block_attention): the GPT blocks
    compute attention on tiles of this many tokens, only those the causal, per-window mask
    leaves open, when that is under `BLOCK_BELOW` of the dense cost; the loss and its gradient
    are the dense ones up to rounding. It pays on long rows of packed short windows (logged data
    of short and long episodes: 1.6-2.9x a gradient step, benchmarks/results/offline). Windows
    alone, whose causal mask closes only about half of their tiles, never take it (long ones
    take chunked attention, `attention_chunk`). Not with dropout (block attention has no
    attention dropout; the paper profile) or micro-batches; 0: never."""
    attention_chunk: int = 512
    """Chunked causal attention on rows longer than this many tokens (two a step) that block
    attention does not take (ours; rlbr.methods.rbt.causal_attention): each chunk of this many
    queries is scored only against the keys at or before it, one row at a time, so the scores
    stay small enough for the cache and half of a long row's are never computed; the outputs are
    the dense ones up to rounding. On windows of whole 1000-step episodes (`traj` bags on
    DeepMind Control) a gradient step runs faster (benchmarks/results/speed/); windows of 256
    steps or fewer (e.g. `fixed:100`) stay dense. Dense while dropout trains (no attention
    dropout), on accelerators (its rows go one at a time, which would leave a GPU idle; not
    measured there) and with 0."""
    micro_batches: int = 1
    """Each gradient step's windows go through the model in this many sequential slices whose
    gradients add up to the whole batch's (ours): activation memory falls n-fold, which lets the
    paper profile's step run on a machine with less memory than it needs in one piece
    (benchmarks/results/speed/)."""


PAPER = RBTConfig(
    layers=3, width=256, heads=4, dropout=0.1, lr=1e-4, warmup_steps=100, batch_size=64,
    min_window=500, pretrain_steps=100, train_every=1000, train_steps=10, refresh_steps=None,
    self_bias=0.0, time_embedding=True, step_inputs=False, least_squares_readout=False,
    relabel_batch=64, pack=False,
)
"""[P]: 3 x 256, 4 heads ([C] has 1), dropout 0.1, batch 64, lr 1e-4 (constant after the 100-step
warm-up: the paper names no decay; [C] warms up 1e-4 -> 1e-3 over 800 steps, then cosine to
1e-4), 500-step training windows. "100 pre-training iterations, then 10 after each new
trajectory" and "10,000 total gradient steps" agree when an iteration is one gradient step and a
trajectory is 1000 env steps: 100 + 10 x 990 = 10,000 over a 1e6-step run ([C] takes 400 + 40 per
1000 steps, about 40,000). Every live step is relabelled every 1000 env steps, as in [C], 64
windows per forward pass (a size for a GPU); windows are never packed."""

PACK_BELOW = 0.5
"""RBTConfig.pack = None packs when the mean real fraction of lone windows is below this."""
BLOCK_BELOW = 0.5
"""RBTConfig.attention_tile: block attention is used when the scores of the open tiles of a
gradient step's rows (padded to tile_pairs' bucket) are under this share of the dense scores,
rows x tokens². A listed score costs more than a dense one (gathers, the merge): on windows of
whole 1000-step episodes, 56% of the dense scores ran 1.1-1.5x faster, on packed rows 29% ran
1.6-2.9x faster (benchmarks/results/offline)."""
