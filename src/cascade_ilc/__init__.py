"""cascade-ilc: cascade 2D model predictive iterative learning control for batch processes."""
