"""Logs as streams: what is neither bytes nor engine.

``formats/`` turns bytes into arrays and back; the engine (``pipeline/``) moves batches.
Between them, this package knows what a log holds and how its topics become one stream:

* :mod:`.inventory`: the topics of an MCAP file or a bag, read cheaply at build time;
* :mod:`.streams`: which topic feeds which field (read and write plans, the log
  parameters), and the merger that decodes, orders and joins topics into batches;
* :mod:`.topic_copy`: ``imupipe convert`` between bag, ros2 and mcap, every topic as it is.
"""
