"""Serial parser throughput, one row per dialect: bytes/s and × the 115200-baud data rate.

    python bench/serial.py [--records N] [--feed BYTES] [--repeat K]

A board at 115200 baud (8N1) delivers at most 11520 bytes/s; a factor of 100 means the
parser needs 1 % of one core to keep up. The data is clean encoded output of each
dialect (imupipe.serial.dialects.benchmark), fed in chunks of ``--feed`` bytes as the
serial reader does.
"""

from __future__ import annotations

import argparse
import contextlib
import io

from imupipe.serial.dialects import benchmark

BAUD_115200_BYTES_PER_S = 115200 / 10  # 8N1: 10 bits per byte


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=int, default=20000, help="samples per dialect")
    ap.add_argument("--feed", type=int, default=4096, help="bytes per parser.feed() call")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    args = ap.parse_args()
    with contextlib.redirect_stdout(io.StringIO()):  # benchmark() prints its own lines
        rates = benchmark(n=args.records, feed_size=args.feed, repeat=args.repeat)
    print(f"serial parser throughput ({args.records} records, {args.feed}-byte feeds)")
    print(f"{'dialect':14s} {'bytes/s':>14s} {'x 115200 baud':>14s}")
    for dialect, rate in rates.items():
        print(f"{dialect:14s} {rate:14,.0f} {rate / BAUD_115200_BYTES_PER_S:13,.0f}x")


if __name__ == "__main__":
    main()
