"""The stages of a mapping run, one module each, in the order ``gom_graph.pipeline`` runs them:

``load`` (open the dataset, read frames) -> ``filters`` (input sanity filters) -> ``odometry``
(pose source, keyframes, step noise) -> ``prior`` (the shape prior) -> ``masks`` (instance masks,
filtered, prompts) -> ``mapping`` (the back-end with the run's refinement) -> ``evaluation``
(metrics against ground truth) -> ``outputs`` (sink, crops, the output folder). ``checks`` tests
every plug-in name up front, ``batch`` maps many sequences, ``progress`` draws the spinners.
"""
