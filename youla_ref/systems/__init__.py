"""Plants, observers, base controllers and Youla parameters of the paper's examples.

One module per example; each builds its blocks from :mod:`youla_ref.closed_loop`.

- :mod:`youla_ref.systems.example1`: Example 1, the loss-of-contraction
  counterexample (Fig 3).
"""
