//! A priority queue for events that mostly arrive in order.
//!
//! A periodic node's next tick, pushed when its tick runs, is later than
//! every tick already queued when the graph's loops share a period (each
//! loop has one tick queued, all within the period ahead): it goes to
//! the back. So does a constant-delay route's next delivery. A binary
//! heap pays a sift through its whole depth for each of them (11 levels
//! at 2 048 routes); here an event no earlier than the last one queued in
//! order is appended to a FIFO, and only the others go to a heap. The
//! top is the greatest of the fronts. Events that keep an order among
//! themselves only (the ticks of one period: a slower loop's next tick
//! lies beyond the faster loops' ones) get a lane each, a FIFO of their
//! own; an event given no lane goes to the heap.
//!
//! The order is `T`'s, greatest first, as `BinaryHeap`'s. Each pop takes
//! the greatest element of what is queued, whichever part holds it, so
//! the sequence popped is the one a binary heap pops for the same pushes
//! (elements that compare equal come out in an order of their own, as a
//! binary heap's do: the simulator's events are totally ordered, the
//! channel's equal entries are identical).

use std::collections::{BinaryHeap, VecDeque};

#[derive(Debug, Clone)]
pub struct InOrderQueue<T: Ord> {
    /// Per lane, pushed in order: greatest at the front, never increasing.
    lanes: Vec<VecDeque<T>>,
    /// The rest.
    heap: BinaryHeap<T>,
    /// Where the greatest element is, kept as elements come and go (the
    /// simulator asks for it several times an event).
    top: Option<Top>,
}

impl<T: Ord> Default for InOrderQueue<T> {
    fn default() -> Self {
        Self::with_lanes(1)
    }
}

/// Where the top is: a lane's front, or the heap's.
#[derive(Debug, Clone, Copy)]
enum Top {
    Lane(usize),
    Heap,
}

impl<T: Ord> InOrderQueue<T> {
    /// One lane (`push` uses it).
    pub fn new() -> Self {
        Self::default()
    }

    /// `lanes` lanes (at least one).
    pub fn with_lanes(lanes: usize) -> Self {
        InOrderQueue {
            lanes: (0..lanes.max(1)).map(|_| VecDeque::new()).collect(),
            heap: BinaryHeap::new(),
            top: None,
        }
    }

    pub fn len(&self) -> usize {
        self.lanes.iter().map(VecDeque::len).sum::<usize>() + self.heap.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Queue `x` in lane 0.
    pub fn push(&mut self, x: T) {
        self.push_in(Some(0), x);
    }

    /// Queue `x` in `lane` (at its back if no greater than its last,
    /// else in the heap), or in the heap (`None`, or a lane not made).
    pub fn push_in(&mut self, lane: Option<usize>, x: T) {
        let above = self.peek().is_none_or(|top| x > *top);
        let at = match lane.and_then(|l| self.lanes.get_mut(l).map(|q| (l, q))) {
            Some((l, q)) if q.back().is_none_or(|last| x <= *last) => {
                q.push_back(x);
                Top::Lane(l)
            }
            _ => {
                self.heap.push(x);
                Top::Heap
            }
        };
        if above {
            self.top = Some(at);
        }
    }

    /// Where the greatest element is, looked for.
    fn find_top(&self) -> Option<Top> {
        let mut best: Option<(Top, &T)> = self.heap.peek().map(|h| (Top::Heap, h));
        for (l, q) in self.lanes.iter().enumerate() {
            if let Some(f) = q.front() {
                if best.is_none_or(|(_, b)| f >= b) {
                    best = Some((Top::Lane(l), f));
                }
            }
        }
        best.map(|(t, _)| t)
    }

    /// The greatest element.
    pub fn peek(&self) -> Option<&T> {
        match self.top? {
            Top::Lane(l) => self.lanes[l].front(),
            Top::Heap => self.heap.peek(),
        }
    }

    /// Remove and return the greatest element.
    pub fn pop(&mut self) -> Option<T> {
        let x = match self.top? {
            Top::Lane(l) => self.lanes[l].pop_front(),
            Top::Heap => self.heap.pop(),
        };
        self.top = self.find_top();
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against a binary heap: random pushes, pops and replacements, with
    /// runs in order (a periodic schedule), runs out of order and equal
    /// keys; the same element popped at every step.
    #[test]
    fn pops_what_a_binary_heap_pops() {
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut rnd = move |m: u64| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed % m
        };
        for case in 0..50 {
            let (mut q, mut h) = (InOrderQueue::with_lanes(2), BinaryHeap::new());
            let mut clock = 0u64;
            for _ in 0..2000 {
                // keys ordered by (time, tag), greatest first: Reverse
                let t = match case % 3 {
                    0 => clock + 64,         // in order (a tick a period on)
                    1 => clock + rnd(128),   // out of order
                    _ => clock + 8 * rnd(4), // many equal times
                };
                let x = std::cmp::Reverse((t, rnd(3)));
                match rnd(4) {
                    0 | 1 => {
                        // lanes 0 and 1, the heap, and a lane not made
                        q.push_in([Some(0), Some(1), None, Some(7)][rnd(4) as usize], x);
                        h.push(x);
                    }
                    2 => {
                        assert_eq!(q.pop(), h.pop());
                    }
                    _ => {
                        if !h.is_empty() {
                            // a binary heap's top replaced: ours popped
                            q.pop();
                            q.push_in(Some(rnd(3) as usize), x);
                            *h.peek_mut().unwrap() = x;
                        }
                    }
                }
                assert_eq!(q.peek(), h.peek());
                assert_eq!(q.len(), h.len());
                if let Some(std::cmp::Reverse((t, _))) = h.peek() {
                    clock = clock.max(*t);
                }
            }
            while let Some(x) = h.pop() {
                assert_eq!(q.pop(), Some(x));
            }
            assert!(q.is_empty() && q.pop().is_none());
        }
    }

    /// Two periodic schedules, a lane each, never touch the heap; in one
    /// lane the slower one's ticks would push the faster one's there.
    #[test]
    fn ticks_of_one_period_stay_in_their_lane() {
        for lanes in [2, 1] {
            let mut q = InOrderQueue::with_lanes(lanes);
            let period = |lane: usize| if lane == 0 { 100 } else { 250 };
            for phase in 0..100u64 {
                q.push_in(Some(0), std::cmp::Reverse((phase, 0)));
            }
            q.push_in(Some(lanes - 1), std::cmp::Reverse((50, 1)));
            for _ in 0..10_000 {
                let std::cmp::Reverse((t, lane)) = *q.peek().unwrap();
                let next = std::cmp::Reverse((t + period(lane), lane));
                q.pop();
                q.push_in(Some(lane.min(lanes - 1)), next);
            }
            assert_eq!(q.heap.is_empty(), lanes == 2, "{lanes} lanes");
            assert_eq!(q.len(), 101);
        }
    }
}
