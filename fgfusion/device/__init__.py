"""Live acquisition: the iNEMO V2 serial protocol, a line protocol, emulator and recorder."""
