"""The paper reproduced: its claims checked, its figures drawn, the exact simulator against ``solve_ivp``
and the sampled environment against the exact simulator."""
