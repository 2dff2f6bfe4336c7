"""``opennerf view``: a web viewer (viser) to look at the map and ask it questions, from a checkpoint or live.

- :mod:`.model`: what the viewer shows (``MapState``, ``CameraView``, ``ViewerAnswer``) and the highlight colours.
- :mod:`.sources`: where it comes from: ``CheckpointSource`` (an engine loaded from a checkpoint) and
  ``LiveSource`` (the running node's ``~/query`` service and ``~/map_cloud`` topic).
- :mod:`.app`: ``ViewerApp``, the viser server (scene, GUI and the worker thread that answers).
- :mod:`.command`: the ``opennerf view`` subcommand.
- :mod:`.browser`: a headless Chromium driven over the DevTools protocol (tests, bench, the README's screenshot).
"""
