"""Control side of the loop: the control stage of P1 and its LQR references."""
