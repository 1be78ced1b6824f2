"""The MPC of one robot: step problem and cost (5), repair (13)-(16), CCPSO, SQP, kernels."""
