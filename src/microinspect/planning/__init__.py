"""Planning in the navigation image: window size, partitioning (Algorithm 1), visit order, per-window depth."""
