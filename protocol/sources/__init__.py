"""Each session source's own messages and its own block of start options (the wire stays
flat: a start's fields are read into the block of the source it names).

A source module here declares its message types with their parsers (``PARSERS``: the
``type`` each message has on the wire), the type a raw binary payload is (``BINARY``),
its options block and the start fields it reads (``Options``, ``OPTION_KEYS``,
``parse_options``). protocol/messages.py puts them together in ``SOURCE_INPUTS``; a new
source is one module here, one entry there, one module under server/sources/.
"""
