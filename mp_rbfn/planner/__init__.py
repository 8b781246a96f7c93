"""A receding-horizon sampling planner on top of the mp-rbfn service (a client only: no torch, no casadi).

``mp_rbfn.planner.demo.run("overtake", "grpc", target, steps)`` reproduces the paper's overtaking example (Fig. 5);
``mp-rbfn demo overtake`` does the same from the shell and writes the figures.
"""
