"""Turning network outputs into matches: the dense warp field and its balanced sampling (``dense``), and
reciprocal nearest-neighbour descriptor matching (``reciprocal``)."""
