"""The cache as storage: where each output lives (``layout``), how it is written so that a killed build never
leaves anything that looks complete (``fs`` + ``manifest``: data first, the manifest naming it last), and the
build's exclusive lock (``lock``). Every writer and reader of the cache goes through here.
"""
