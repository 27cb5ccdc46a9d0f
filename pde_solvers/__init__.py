"""pde_solvers package."""
