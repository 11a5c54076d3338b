//! A static 3-D k-d tree for k-nearest-neighbour queries over one frame's points.
//!
//! Built once per cycle by median splits over an index array (no per-node allocation), queried
//! with a bounded max-heap; a few hundred to a few thousand points is its range.

use std::collections::BinaryHeap;

use nalgebra::Point3;

/// Squared distance and index, ordered by distance (for the max-heap).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Candidate(f32, u32);

impl Eq for Candidate {}
impl PartialOrd for Candidate {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Candidate {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0).then(self.1.cmp(&other.1))
    }
}

/// The tree: `order` is the points' indices arranged as an implicit balanced tree.
#[derive(Debug, Clone)]
pub struct KdTree<'a> {
    points: &'a [Point3<f32>],
    order: Vec<u32>,
}

impl<'a> KdTree<'a> {
    /// Builds the tree over `points` (kept by reference).
    pub fn new(points: &'a [Point3<f32>]) -> Self {
        let mut order: Vec<u32> = (0..points.len() as u32).collect();
        build(points, &mut order, 0);
        KdTree { points, order }
    }

    /// The `k` nearest points to `points[query]`, excluding itself: (squared distance, index),
    /// nearest first.
    pub fn nearest_excluding(&self, query: usize, k: usize) -> Vec<(f32, u32)> {
        let mut heap = BinaryHeap::with_capacity(k + 1);
        if k > 0 {
            self.search(&self.order, 0, &self.points[query], query as u32, k, &mut heap);
        }
        let mut out: Vec<(f32, u32)> = heap.into_iter().map(|Candidate(d, i)| (d, i)).collect();
        out.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        out
    }

    fn search(
        &self,
        nodes: &[u32],
        depth: usize,
        q: &Point3<f32>,
        skip: u32,
        k: usize,
        heap: &mut BinaryHeap<Candidate>,
    ) {
        if nodes.is_empty() {
            return;
        }
        let mid = nodes.len() / 2;
        let idx = nodes[mid];
        let p = &self.points[idx as usize];
        if idx != skip {
            let d = (p - q).norm_squared();
            if heap.len() < k {
                heap.push(Candidate(d, idx));
            } else if heap.peek().is_some_and(|w| d < w.0) {
                heap.pop();
                heap.push(Candidate(d, idx));
            }
        }
        let axis = depth % 3;
        let diff = q[axis] - p[axis];
        let (near, far) =
            if diff < 0.0 { (&nodes[..mid], &nodes[mid + 1..]) } else { (&nodes[mid + 1..], &nodes[..mid]) };
        self.search(near, depth + 1, q, skip, k, heap);
        if heap.len() < k || heap.peek().is_some_and(|w| diff * diff < w.0) {
            self.search(far, depth + 1, q, skip, k, heap);
        }
    }
}

fn build(points: &[Point3<f32>], nodes: &mut [u32], depth: usize) {
    if nodes.len() <= 1 {
        return;
    }
    let axis = depth % 3;
    let mid = nodes.len() / 2;
    nodes.select_nth_unstable_by(mid, |a, b| points[*a as usize][axis].total_cmp(&points[*b as usize][axis]));
    let (left, right) = nodes.split_at_mut(mid);
    build(points, left, depth + 1);
    build(points, &mut right[1..], depth + 1);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn matches_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let points: Vec<Point3<f32>> = (0..400)
            .map(|_| Point3::new(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(0.0..2.0)))
            .collect();
        let tree = KdTree::new(&points);
        for q in (0..400).step_by(7) {
            let got = tree.nearest_excluding(q, 20);
            let mut brute: Vec<(f32, u32)> = points
                .iter()
                .enumerate()
                .filter(|(i, _)| *i != q)
                .map(|(i, p)| ((p - points[q]).norm_squared(), i as u32))
                .collect();
            brute.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            brute.truncate(20);
            assert_eq!(got, brute, "query {q}");
        }
        assert!(KdTree::new(&points[..1]).nearest_excluding(0, 5).is_empty());
    }
}
