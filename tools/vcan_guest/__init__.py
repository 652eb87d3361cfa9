"""Guest side of ``dualbeacon vcan test``: initramfs ``init``, ``stage2.sh`` and the step runner."""
