"""Control laws (Fang et al. 2002 eq. 27 and others), saturation, convergence and the servo step."""
