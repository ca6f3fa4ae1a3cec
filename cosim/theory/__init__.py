"""The analytical model: pure functions, numpy broadcasting, SI units.

Rates in bit per channel use (fbl) or bit/s (capacities), theta in 1/bit,
bandwidth in Hz, delays in s. See docs/model.md section 2.
"""

from cosim.theory.allocation import (
    PREDICTED_KEYS,
    Allocation,
    LinkModel,
    NetworkModel,
    fallback_allocation,
    knee,
    network_stage,
)
from cosim.theory.bounds import (
    decay_rate,
    delay_bound,
    downlink_arrival_rate,
    log_loop_loss,
    log_loop_loss_union,
    loop_loss,
    uplink_departure_rate,
    violation_probability,
)
from cosim.theory.capacity import capacity_per_hz, effective_capacity, mean_frame_bits
from cosim.theory.fbl import dispersion, fbl_rate, paper_rate, qinv, shannon_rate
from cosim.theory.fdma import FdmaResult, fdma_stage, max_loops
from cosim.theory.snc import (
    Arrivals,
    Service,
    decay_exponent,
    exponential_service,
    frame_service,
)
from cosim.theory.snc import delay_bound as snc_delay_bound
from cosim.theory.snc import delay_quantile as snc_delay_quantile
from cosim.theory.snc import log_cycle_bound as snc_log_cycle_bound
from cosim.theory.snc import log_delay_bound as snc_log_delay_bound
from cosim.theory.snc import log_loss_bound as snc_log_loss_bound
from cosim.theory.stability import (
    agv_continuous,
    agv_discrete,
    dare_lyapunov,
    lqr_gain,
    stability_terms,
)

__all__ = [
    "Arrivals", "Service", "decay_exponent", "exponential_service", "frame_service",
    "snc_delay_bound", "snc_delay_quantile", "snc_log_cycle_bound", "snc_log_delay_bound",
    "snc_log_loss_bound",
    "PREDICTED_KEYS", "Allocation", "FdmaResult", "LinkModel", "NetworkModel", "agv_continuous",
    "agv_discrete", "capacity_per_hz", "dare_lyapunov", "decay_rate", "delay_bound", "dispersion",
    "downlink_arrival_rate", "effective_capacity", "fallback_allocation", "fbl_rate",
    "fdma_stage", "knee", "log_loop_loss", "log_loop_loss_union", "loop_loss", "lqr_gain",
    "max_loops",
    "mean_frame_bits", "network_stage", "paper_rate", "qinv", "shannon_rate", "stability_terms",
    "uplink_departure_rate", "violation_probability",
]
