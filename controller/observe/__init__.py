"""Looking at the robot: the tick as Foxglove channels, served live and recorded to MCAP.

:mod:`~controller.observe.topics` names the channels, :mod:`~controller.observe.scene`
builds their messages from what a tick saw, :mod:`~controller.observe.view` is the sink
that publishes them after each tick, :mod:`~controller.observe.session` owns the SDK
context with its WebSocket server and MCAP file, and :mod:`~controller.observe.layout`
is the Foxglove layout shipped for these channels.
"""
