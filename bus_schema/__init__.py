"""The auro bus contract: messages, key expressions, codec, the async Bus over zenoh, sim clock."""
