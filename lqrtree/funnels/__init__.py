"""Funnels and their certificates.  :mod:`.transverse`: the gait's phase-indexed funnel."""
