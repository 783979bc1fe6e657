"""Control laws (Fang et al. 2002 eq. 27 and others) behind one interface (``law``), looked up by name
(``laws``), the convergence stop and the servo step."""
