"""The latency suite: planning cost against the compute floor (`wmplan bench ...`).

* `models`: world-model sizes (tiny, small, paper, scaled 750M-class), the tokenizer of a
  token count, random weights;
* `flops`: FLOPs from the shapes (nav CDiT iteration, history, rollout; tokenizers; a plan);
* `xla`: XLA's FLOP count of the loop-free pieces (lowered, its dots, compiled) as a check;
* `ceiling`: the measured bf16 / f32 matmul ceiling and memory bandwidth, the floors and the
  fractions reached;
* `timing`: AOT compile with memory analysis, timed calls (median, spread), JSON, header;
* `planning`: one plan (`Agent.act`) timed and broken down (CompACT Fig. 1);
* `sweeps`: population, rollouts, horizon, unmasking steps, size, agents, precision;
* `training`: train-step throughput of the tokenizers and the world model;
* `closed_loop`: closed-loop MPC throughput in MJX;
* `table`, `plots`: the printed table; breakdown, tokens, sweep and Fig. 8 bubble pictures;
* `cli`: the arguments of `wmplan bench planning | sweep | train | ceiling`.

Nothing here imports JAX at package import (nor does `cli`), so `wmplan.cli` can build its
parser before `runtime.configure()`.
"""
