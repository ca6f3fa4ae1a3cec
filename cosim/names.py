"""Names shared by every layer: the links, and the named choices of the model (a leaf module).

The scenario schema, the theory, the packet engines, the log reader and the
Monte Carlo analysis all read these, so that a choice is spelled once
(docs/model.md section 4). Default first.
"""

#: the two links of a loop, in the order every summary lists them
LINKS = ("uplink", "downlink")
#: per-link service models: the frame service of section 2, and the verification servers
SERVICES = ("fading", "exponential", "deterministic")
#: fading laws of the power gain
FADINGS = ("rayleigh", "awgn", "nakagami")
#: per-frame rate formulas
RATE_MODELS = ("fbl", "shannon", "paper")
#: the packet engines
ENGINES = ("simpy", "vector")
#: orders of a shared link's queue: arrival order, or earliest absolute deadline first
SCHEDULERS = ("fifo", "edf")
