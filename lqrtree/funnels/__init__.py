"""Funnels and their certificates: the verifiers (:mod:`.verifiers`), the walker's fitted funnels (:mod:`.fitted`)."""
