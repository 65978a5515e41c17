"""Acquisition benchmark: serial parse throughput, simulator cost, publishing cost.

    python benchmarks/bench_acquisition.py [--seconds S]

Targets (issue 4): the serial reader parses >= 60,000 records/s on one core (20 x one
suit at 200 Hz); the simulator's cost per suit-second is reported, and the cost of
publishing one suit-second (15 sensors x 100 Hz of ImuSample and Truth) on Zenoh.
"""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np

from margsuit.server.transport import bus, messages

from margsuit.server.acquisition import protocol
from margsuit.server.acquisition.service import SIMULATION_BLOCK_S, default_mapping
from margsuit.server.acquisition.serial_source import HubDecoder
from margsuit.server.acquisition.simulator import Simulator, SimulatorParams


def hub_stream(seconds: float, rate_hz: float = 200.0, text: bool = False) -> tuple[bytes, int]:
    """Bytes of one 15-sensor suit at ``rate_hz`` for ``seconds``, and its record count."""
    simulator = Simulator(SimulatorParams(rate_hz=rate_hz), seed=1)
    count = int(seconds * rate_hz)
    block = simulator.next_block(count)
    indices = np.arange(15)
    parts = []
    for k in range(count):
        t_us = int(block.t_s[k] * 1e6)
        if text:
            values = np.concatenate([block.gyr[k], block.acc[k], block.mag[k]], axis=1)
            parts += [protocol.encode_line(t_us, i, values[i].tolist()) for i in indices]
        else:
            records = protocol.records_array(indices, block.flags[k], block.gyr[k], block.acc[k], block.mag[k])
            parts.append(protocol.encode_frame(t_us, k, records))
    return b"".join(parts), count * 15


def bench_parse(seconds: float) -> None:
    for text in (False, True):
        stream, records = hub_stream(seconds, text=text)
        chunk = 4096  # about what one serial read returns at 921600 baud
        start = time.process_time()
        parser = protocol.StreamParser()
        for position in range(0, len(stream), chunk):
            parser.feed(stream[position : position + chunk])
        parse_s = time.process_time() - start
        start = time.process_time()
        parser = protocol.StreamParser()
        decoder = HubDecoder(default_mapping())
        encode = messages.encode
        for position in range(0, len(stream), chunk):
            for decoded in decoder.decode(parser.feed(stream[position : position + chunk]), wall_ns=0):
                encode(decoded.sample)
        full_s = time.process_time() - start
        assert parser.counters.records == records, parser.counters
        name = "text  " if text else "binary"
        print(f"serial {name}: parse {records / parse_s:>11,.0f} records/s; "
              f"parse + decode + encode {records / full_s:>9,.0f} records/s "
              f"({records} records, {len(stream) / 1e6:.1f} MB)")


def bench_simulator(seconds: float) -> None:
    for rate_hz in (100.0, 200.0):
        simulator = Simulator(SimulatorParams(rate_hz=rate_hz), seed=2)
        block = max(1, round(rate_hz * SIMULATION_BLOCK_S))
        blocks = int(seconds * rate_hz / block)
        start = time.process_time()
        for _ in range(blocks):
            simulator.next_block(block)
        cost = (time.process_time() - start) / (blocks * block / rate_hz)
        print(f"simulator at {rate_hz:g} Hz: {1e3 * cost:.2f} ms CPU per suit-second (15 sensors, blocks of {block})")


def bench_publish(seconds: float) -> None:
    """Encode and put one suit-second of ImuSample + Truth, with a subscriber in another session."""
    endpoint = bus.free_tcp_endpoint()
    received = [0]
    done = threading.Event()
    suit_seconds = max(1, int(seconds))
    expected = suit_seconds * 100 * 15 * 2

    def on_sample(_sample) -> None:
        received[0] += 1
        if received[0] == expected:
            done.set()

    with bus.open_session(listen=[endpoint]) as source, bus.open_session(connect=[endpoint], listen=[]) as sink:
        subscriber = sink.declare_subscriber("margsuit/bench/**", on_sample)
        imu = [bus.publisher(source, bus.imu_key("bench", f"s{i}")) for i in range(15)]
        truth = [bus.publisher(source, bus.truth_key("bench", f"s{i}")) for i in range(15)]
        while not imu[-1].matching_status.matching:
            time.sleep(0.01)
        simulator = Simulator(SimulatorParams(), seed=3)
        block = simulator.next_block(100)
        gyr, acc, mag, q = block.gyr.tolist(), block.acc.tolist(), block.mag.tolist(), block.q_E_S.tolist()
        encode = messages.encode
        start_cpu, start_wall = time.process_time(), time.perf_counter()
        for second in range(suit_seconds):
            for k in range(100):
                seq = second * 100 + k
                for i in range(15):
                    imu[i].put(encode(messages.ImuSample(seq, seq, gyr[k][i], acc[k][i], mag[k][i], 0, i)))
                    truth[i].put(encode(messages.Truth(seq, seq, q[k][i])))
        put_wall = time.perf_counter() - start_wall
        done.wait(30)
        cpu = time.process_time() - start_cpu
        subscriber.undeclare()
    print(f"publish: {1e3 * put_wall / suit_seconds:.1f} ms wall per suit-second in put() "
          f"(3000 puts); {1e3 * cpu / suit_seconds:.1f} ms CPU per suit-second incl. the subscriber; "
          f"received {received[0]}/{expected}")


def _count_samples(endpoint: str, seconds: float, results) -> None:
    """Child process: subscribe to every imu stream, count samples and their age on arrival."""
    counts, ages = [0], []

    def on_sample(sample) -> None:
        counts[0] += 1
        if counts[0] % 50 == 0:
            ages.append(time.time_ns() - messages.decode(messages.ImuSample, sample.payload.to_bytes()).t_ns)

    with bus.open_session(connect=[endpoint], listen=[]) as session:
        subscriber = session.declare_subscriber("margsuit/*/imu/*", on_sample)
        results.put("ready")
        time.sleep(seconds)
        subscriber.undeclare()
    results.put((counts[0], ages))


def bench_live(suits: int, seconds: float) -> None:
    """run_simulation for ``suits`` suits in real time; the subscriber runs in another process."""
    import multiprocessing

    from margsuit.server.acquisition.service import run_simulation

    endpoint = bus.free_tcp_endpoint()
    context = multiprocessing.get_context("spawn")
    results = context.Queue()
    with bus.open_session(listen=[endpoint]) as session:
        child = context.Process(target=_count_samples, args=(endpoint, seconds + 3.0, results))
        child.start()
        assert results.get(timeout=30) == "ready"
        time.sleep(0.5)  # let the two sessions exchange their subscriptions
        stop = threading.Event()
        thread = threading.Thread(target=run_simulation, args=(session, [f"suit{k}" for k in range(suits)], 100.0, 0, stop))
        start_cpu, start_wall = time.process_time(), time.perf_counter()
        thread.start()
        time.sleep(seconds)
        stop.set()
        thread.join()
        cpu, wall = time.process_time() - start_cpu, time.perf_counter() - start_wall
        count, ages = results.get(timeout=30)
        child.join()
    expected = suits * 15 * 100 * wall
    ages_ms = np.array(ages) / 1e6
    print(f"live sim, {suits} suits x 15 sensors x 100 Hz: source process {100 * cpu / wall:.0f} % of one core; "
          f"subscriber got {count} imu samples (~{expected:.0f} expected, ImuSample+Truth published); "
          f"age on arrival median {np.median(ages_ms):.1f} ms, p99 {np.percentile(ages_ms, 99):.1f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds of suit data per measurement (default 5)")
    parser.add_argument("--suits", type=int, default=8, help="suits of the live simulation run (default 8)")
    args = parser.parse_args()
    bench_parse(args.seconds)
    bench_simulator(args.seconds)
    bench_publish(args.seconds)
    bench_live(args.suits, args.seconds)


if __name__ == "__main__":
    main()
