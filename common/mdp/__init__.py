"""The course's foundations, a room of their own: exact planning and tabular learning.

- `planning`: finite MDPs and their exact solutions (value iteration, policy
  iteration, policy evaluation, Q of a policy, the best epsilon-greedy
  policy: SARSA's fixed point).
- `gridworld`: the course's 4x3 grid world and a chain, each described once
  as weighted outcomes, from which both the exact MDP and a Gymnasium env are
  built; `ExactModel` gives a learned Q's distance to Q*.
- `tabular`: TD(0), Q-learning, SARSA and fitted linear Q-learning, the
  reference learners checked against `planning` on those worlds.
- `toy_text`: the exact MDP of a Gymnasium toy-text env (FrozenLake,
  CliffWalking, Taxi) from its transition table `env.unwrapped.P`.

Nothing outside this package is needed to use it but numpy and gymnasium;
the distributed job uses it as ground truth (q_error against Q*).
"""
