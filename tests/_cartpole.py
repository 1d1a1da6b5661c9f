"""Tiny cart-pole run settings for the figure tests: every structure of the paper's runs
(two seeds, windows within episodes, tests, the long rollouts, the mass sweep, the
trajectories), at sizes that train in seconds. Tests put them in
``cartpole_runs.SETTINGS`` under the scale they exercise."""

TINY_CARTPOLE = dict(seeds=(0, 2), epochs=4, batch=4, window=20, episode=40, test_every=2,
                     test_horizon=40, save_every=2, progress_seconds=1e9,
                     bb_learning_rates=(1e-3,), bb_screen_epochs=None, long_episodes=2,
                     sweep_episodes=1, sweep_per_range=2, sweep_batch=2, trajectory_episodes=1)
