"""The coverage core: the grid, psi and its decay, each drone's view, the CBF-QP and the one coverage step."""
