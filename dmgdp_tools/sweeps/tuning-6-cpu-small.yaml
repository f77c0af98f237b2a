# tuning round 6 (not yet run): the pair D sees. reports/disc-probe found that with the
# data successor (s', a') as the second pair, D judges actions by inverse dynamics and S_D pulls pi(s)
# towards the logged action: a second, stricter BC. `disc_pair: neighbour` gives D the nearest state
# of another episode instead (Prop. 3's neighbouring pair, without the dynamics). For the same
# tuning budget, `dql` gets one setting of its own not tried before: the official code's Q term
# (one critic at random, normalised by the other's |Q(s, pi(s))|). Tuning seed 0, 30k steps.
#   dmgdp sweep tuning-6-cpu-small --sequential     (start two; about 4 hours of one core each here)
name: tuning-6-cpu-small
datasets: [d4rlgen/halfcheetah/medium-v0, d4rlgen/halfcheetah/medium-replay-v0]
seeds: [0]
steps: 30000
variants:
  dmgdp-neighbour: {algo: dmgdp, disc_pair: neighbour}
  dql-qterm-official: {algo: dql, q_term: diffusion_ql}
set: {eval_every: 15000, eval_episodes: 10, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 2
