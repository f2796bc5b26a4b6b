"""The web app (``jenga-viz serve``): a viser page per browser tab.

* ``server``   - the viser server, ports, the shared agent, the physics cap
* ``session``  - one tab's game: moves, modes, undo, overlays, the busy lock
* ``scene``    - one tab's 3D scene: wooden blocks, table, lights, camera; pose updates
* ``panels``   - one tab's control panel (viser GUI)
* ``backends`` - what moves the blocks: pybullet, or the rules view
* ``physics_process`` - a pybullet game in a child process (the server's GIL stays free)
* ``client_errors`` - malformed client messages: the first of a kind whole, then short rate-limited lines
* ``players``  - the agent, the random fallback and the solver as players
* ``training`` - the background trainer thread
* ``probe``    - a minimal viser websocket client, for the benchmark and tests
* ``geometry`` - block sizes, resting poses, quaternions
"""
