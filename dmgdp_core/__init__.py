"""The offline learner (torch): the schedule, networks, policies, losses, the agent of Algorithm 1,
its configuration, data and replay, training, checkpoints, evaluation, the training bench, the Figure 1 task."""
