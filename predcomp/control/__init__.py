"""Control: the QP wrapper, the LTV-MPC on the (mismatched) bicycle model, the geometric
baselines, the compensators and the controller stacks the loop calls."""
