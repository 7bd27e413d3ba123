"""Semantic BEV inpainting: a DeepFill v1 style network adapted to class maps.

Modules: ``config`` (InpaintConfig), ``resample`` (majority pooling between 0.2 m and 0.4 m),
``blocks``/``attention``/``model`` (the network), ``data``/``losses``/``train`` (training),
``evaluate``/``baselines`` (metrics and simple fills), ``infer`` (the ``Inpainter`` API the
service uses) and ``cli`` (``imagine train``, ``eval-inpaint``, ``inpaint``).
"""
