"""cosim: a discrete-event network-control co-simulator.

The analytical model (finite-blocklength rates, effective capacity, the
delay/loss bounds of the two queues in tandem, the stability inequality and
the network stage of P1) lives in :mod:`cosim.theory`; scenarios in
:mod:`cosim.scenario`; the command line in :mod:`cosim.cli`.
"""

__version__ = "0.1.0"
