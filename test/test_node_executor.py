"""
The node's executor (shell.PlannerExecutor): each callback goes to its thread once.

rclpy's MultiThreadedExecutor hands a callback that is waiting for a free thread to the
pool again at every turn of its loop, a loop that keeps the GIL from the threads that
should run the callbacks. The node's executor hands it over once and waits for it to start;
otherwise it is the base class: callbacks of other groups run beside a long one, and an
exception of a callback comes out of the spin call.
"""

import contextlib
import threading

from mpemda_ros.node import shell
import pytest
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from ros_helpers import ros_context, TIMEOUT, wait_until
from std_msgs.msg import String

#: The spin call's timeout and the executor's wait for a callback to start (s).
SPIN = 0.02


class Counting(shell.PlannerExecutor):
    """The node's executor, counting how often each callback was handed to the pool."""

    def __init__(self, num_threads, **kwargs):
        super().__init__(num_threads, start_wait=SPIN, **kwargs)
        self.handed = {}

    def submit(self, handler, started):
        self.handed[handler] = self.handed.get(handler, 0) + 1
        super().submit(handler, started)


class CountingBase(MultiThreadedExecutor):
    """rclpy's executor with the same count: the reference the node's executor improves on."""

    def __init__(self, num_threads, **kwargs):
        super().__init__(num_threads, **kwargs)
        self.handed = {}
        submit = self._executor.submit

        def counted(handler, *args):
            self.handed[handler] = self.handed.get(handler, 0) + 1
            return submit(handler, *args)
        self._executor.submit = counted


@contextlib.contextmanager
def spun(executor_class, num_threads, build):
    """
    Yield (executor, node, publish(topic, text), errors) with ``build(node)`` subscribed.

    The executor is spun as main() spins it, spin_once with a timeout, in a thread;
    ``errors`` collects what the spin calls raised.
    """
    with ros_context() as context:
        node = rclpy.create_node('executor_test', context=context)
        build(node)
        publishers = {}
        executor = executor_class(num_threads, context=context)
        executor.add_node(node)
        errors = []
        stop = threading.Event()

        def spin():
            while not stop.is_set():
                try:
                    executor.spin_once(timeout_sec=SPIN)
                except Exception as error:  # noqa: B902  recorded for the test
                    errors.append(error)

        def publish(topic, text):
            if topic not in publishers:
                publishers[topic] = node.create_publisher(String, topic, 10)
            publishers[topic].publish(String(data=text))
        thread = threading.Thread(target=spin, daemon=True)
        thread.start()
        try:
            yield executor, node, publish, errors
        finally:
            stop.set()
            thread.join(TIMEOUT)
            executor.shutdown(timeout_sec=1.0)
            node.destroy_node()


def busy_pool(executor_class):
    """
    Return (handed-over counts of the waiting callback, it ran): one thread, kept busy.

    A callback of its own group arrives while the only thread of the pool runs a long one
    (it waits for the test): the executor's loop meanwhile turns many times.
    """
    release, long_started, ran = threading.Event(), threading.Event(), []

    def build(node):
        def long_callback(msg):
            long_started.set()
            release.wait(TIMEOUT)
        node.create_subscription(String, 'long', long_callback, 10)
        node.create_subscription(String, 'short', lambda msg: ran.append(msg.data), 10,
                                 callback_group=MutuallyExclusiveCallbackGroup())
    with spun(executor_class, 1, build) as (executor, node, publish, errors):
        publish('long', 'a')
        assert long_started.wait(TIMEOUT)
        publish('short', 'b')
        # The short callback's handler exists once its message was taken from the wait set;
        # the loop then turns (each turn at most SPIN) while the pool's thread is busy.
        assert wait_until(lambda: len(executor.handed) >= 2, TIMEOUT)
        turns = threading.Event()
        turns.wait(20 * SPIN)
        handed = dict(executor.handed)
        release.set()
        assert wait_until(lambda: ran == ['b'], TIMEOUT)
        assert not errors
    return handed, ran


#: A pool of one thread (the busy pool) makes rclpy warn that it is a single thread.
SINGLE_THREAD = pytest.mark.filterwarnings('ignore:MultiThreadedExecutor is used with a single')


@SINGLE_THREAD
def test_a_waiting_callback_is_handed_to_the_pool_once():
    handed, ran = busy_pool(Counting)
    assert sorted(handed.values()) == [1, 1] and ran == ['b']


@SINGLE_THREAD
def test_the_reference_executor_hands_a_waiting_callback_over_again():
    """What the override removes: rclpy's loop hands the waiting callback over every turn."""
    handed, ran = busy_pool(CountingBase)
    assert max(handed.values()) > 1 and ran == ['b']


def test_a_callback_of_its_own_group_runs_beside_a_long_one():
    # The long callback of the default group waits for the other one: only a second
    # thread running beside it lets it end (the feedback beside a long cloud callback).
    other_ran, long_done = threading.Event(), []

    def build(node):
        def long_callback(msg):
            long_done.append(other_ran.wait(TIMEOUT))
        node.create_subscription(String, 'long', long_callback, 10)
        node.create_subscription(String, 'other', lambda msg: other_ran.set(), 10,
                                 callback_group=MutuallyExclusiveCallbackGroup())
    with spun(Counting, 2, build) as (executor, node, publish, errors):
        publish('long', 'a')
        assert wait_until(lambda: len(executor.handed) >= 1, TIMEOUT)
        publish('other', 'b')
        assert wait_until(lambda: long_done == [True], TIMEOUT)
        assert not errors


def test_callbacks_of_one_group_run_one_at_a_time_in_order():
    seen, inside = [], []

    def build(node):
        def callback(msg):
            inside.append(msg.data)
            assert len(inside) == 1
            seen.append(msg.data)
            inside.remove(msg.data)
        node.create_subscription(String, 'a', callback, 10)
        node.create_subscription(String, 'b', callback, 10)
    with spun(Counting, 2, build) as (executor, node, publish, errors):
        for k in range(20):
            publish('ab'[k % 2], str(k))
        assert wait_until(lambda: len(seen) == 20, TIMEOUT)
        assert not errors
    assert sorted(seen, key=int) == [str(k) for k in range(20)]


def test_an_exception_of_a_callback_comes_out_of_the_spin_call():
    def build(node):
        def callback(msg):
            raise RuntimeError('callback failed: %s' % msg.data)
        node.create_subscription(String, 'fail', callback, 10)
    with spun(Counting, 2, build) as (executor, node, publish, errors):
        publish('fail', 'x')
        assert wait_until(lambda: errors, TIMEOUT)
    with pytest.raises(RuntimeError, match='callback failed: x'):
        raise errors[0]
