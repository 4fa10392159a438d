"""Control: the LTV-MPC path tracker and the longitudinal speed loop."""
