"""The wire: key expressions, messages, codec and validation, Zenoh configuration, the asyncio bridge."""
