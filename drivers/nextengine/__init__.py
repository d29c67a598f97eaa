"""Driver for a NextEngine-style USB turntable scanner (protocol in ``PROTOCOL.md``)."""
