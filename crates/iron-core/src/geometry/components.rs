//! Connected components of a triangle mesh and IRON's "keep the largest component" filter.

use super::TriMesh;

/// Union-find over vertex indices with path halving and union by size.
struct DisjointSets {
    parent: Vec<u32>,
    size: Vec<u32>,
}

impl DisjointSets {
    fn new(n: usize) -> Self {
        Self {
            parent: (0..n as u32).collect(),
            size: vec![1; n],
        }
    }

    fn find(&mut self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            let p = self.parent[x as usize];
            self.parent[x as usize] = self.parent[p as usize];
            x = p;
        }
        x
    }

    fn union(&mut self, a: u32, b: u32) {
        let (mut a, mut b) = (self.find(a), self.find(b));
        if a == b {
            return;
        }
        if self.size[a as usize] < self.size[b as usize] {
            std::mem::swap(&mut a, &mut b);
        }
        self.parent[b as usize] = a;
        self.size[a as usize] += self.size[b as usize];
    }
}

/// Labels every triangle with its connected component, where two triangles are connected when
/// they share a vertex *index* (coincident but distinct vertices do not connect). Labels are
/// `0..count`, numbered in order of each component's first triangle. Returns
/// `(labels, count)`. Indices must be in range.
pub fn triangle_components(mesh: &TriMesh) -> (Vec<u32>, usize) {
    let mut sets = DisjointSets::new(mesh.positions.len());
    for &[a, b, c] in &mesh.triangles {
        sets.union(a, b);
        sets.union(a, c);
    }
    let mut label_of_root = vec![u32::MAX; mesh.positions.len()];
    let mut count = 0u32;
    let labels = mesh
        .triangles
        .iter()
        .map(|tri| {
            let root = sets.find(tri[0]) as usize;
            if label_of_root[root] == u32::MAX {
                label_of_root[root] = count;
                count += 1;
            }
            label_of_root[root]
        })
        .collect();
    (labels, count as usize)
}

/// IRON's clean-up after marching cubes: the connected component (through shared vertices) with
/// the **most triangles**, ties going to the component that appears first. Triangle count rather
/// than area because marching-cubes triangles have comparable sizes and the count is exact;
/// floaters are small either way. Unused vertices are dropped, attributes kept, and the order of
/// the kept vertices and triangles is preserved. A mesh without triangles comes back without
/// vertices.
pub fn largest_component(mesh: &TriMesh) -> TriMesh {
    let (labels, count) = triangle_components(mesh);
    let mut sizes = vec![0usize; count];
    for &l in &labels {
        sizes[l as usize] += 1;
    }
    // max_by_key keeps the last maximum; iterate in reverse so the first one wins ties.
    let best = sizes
        .iter()
        .enumerate()
        .rev()
        .max_by_key(|(_, s)| **s)
        .map(|(i, _)| i as u32);
    let keep: Vec<bool> = labels.iter().map(|&l| Some(l) == best).collect();
    mesh.select_triangles(&keep)
}
