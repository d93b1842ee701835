"""The gradient-based inverse: muscle activations from 2D features (``facejax fit``).

``observe`` (the differentiable observation model), ``frame`` (per-frame quasi-static fitting),
``sequence`` (dynamic fitting of a clip's excitations), ``uncertainty`` (Gauss–Newton standard
deviations and identifiability).
"""
