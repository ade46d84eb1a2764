"""The Nomad 200 serial protocol (sans-IO codec) and its pyserial transport."""
