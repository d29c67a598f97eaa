"""The simulated NextEngine-style scanner: firmware model, pyusb backend, socket server, CLI."""
