"""The Zenoh bus (sessions, publishers, subscribers) and the message types of every key."""
