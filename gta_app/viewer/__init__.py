"""Rerun logging shared by live runs and replay.

`sink.Viewer` is what the session and `replay` feed: a consumer behind bounded queues that
never blocks its producers. `drawing` turns each message into rerun entities, `process`
opens the sink (an .rrd file, a native viewer window or a local web viewer, each rerun
process bound to 127.0.0.1) and `playback.play` feeds a recording through the same logging.
"""
