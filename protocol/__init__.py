"""Message schemas and key expressions shared by every skyherd process."""
