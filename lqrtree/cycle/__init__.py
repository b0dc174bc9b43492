"""A walker's goal, its hybrid limit cycle, by concept: the gait (:mod:`.gait`), its time-indexed
Riccati and core form (:mod:`.riccati`), the core's certificates (:mod:`.certificates`), the basin
(:mod:`.basin`), the goal as a tree and the success test (:mod:`.judge`), its certified sets as tests on states (:mod:`.sets`), and the goal assembled
(:mod:`.goal`).  The phase-indexed alternative: :mod:`lqrtree.control.transverse`,
:mod:`lqrtree.funnels.transverse`."""
