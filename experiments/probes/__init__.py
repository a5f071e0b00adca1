"""Research probes of the data and the learners (state-based BC and CQL on the simulator's
ground truth, the critic's gripper preference, checkpoint-selection rules, a policy's action
scale): programs that answer a question about a method, run as
`python -m experiments.probes.<name>`. The speed and scale measurements are in benchmarks/."""
