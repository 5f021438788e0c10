"""cartpend_ros: what the ``simulator`` and ``controller`` nodes share of ROS 2, and nothing of either.

Modules (import the one you need; this package imports none of them itself):

``executor``       :func:`~cartpend_ros.executor.make_executor`, the executor both nodes spin
``run``            :func:`~cartpend_ros.run.run_node`, a node's ``main``: start-up errors, signals, spin
``qos``            :func:`~cartpend_ros.qos.stream_qos`, the QoS of the published streams
``subscriptions``  raw subscriptions that drain their backlog, and decoding their samples
``realtime``       SCHED_FIFO for a node's threads, timer slack
``logs``           log lines by level name, throttled per key
``params``         :class:`~cartpend_ros.params.RosParameters`, typed ROS parameters from a schema
``cdr``            reading and writing the two hot messages as CDR bytes (pure Python, no rclpy)

The layers: cartpend_msgs and rclpy below, the nodes (``cartpend_sim.nodes``, ``cartpend_control.nodes``)
above; nothing here imports cartpend_sim or cartpend_control (a schema is passed in, never imported).
"""
