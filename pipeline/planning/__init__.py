"""Dwell-time-aware exploration planning (the future work of the dissertation's chapter 5).

Pure code: the planner constraints derived from the chapter-3 dwell-time conditions
(:mod:`.dwell`), the world and its coverage (:mod:`.world`), Dubins motions through OMPL
(:mod:`.dubins`), the tour planners (:mod:`.tours`) and the smoothing of a planned path
into a reference trajectory that satisfies Assumption 3.5 (:mod:`.reference`).
No Hydra, no files.
"""
