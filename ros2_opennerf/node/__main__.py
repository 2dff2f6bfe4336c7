"""``python -m ros2_opennerf.node``: the node (same as the ``opennerf_node`` console script)."""

from ros2_opennerf.node import main

raise SystemExit(main())
